"""`export_profile(run_dir, profile_dir)`: see export.onnx_export (kept here for the contract's import path)."""
from export.onnx_export import export_profile

__all__ = ["export_profile"]
