"""Shipping a trained run as the default model (`imitator ship`): it sits above model, export and tracking,
which it composes; none of them imports it."""
