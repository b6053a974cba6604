"""Python client of the Imitator service (`imitator.client`): sync and async, on httpx and websockets."""
