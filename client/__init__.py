"""Python client of the Imitator service (`imitator.client`): sync and async, on httpx and websockets.

from imitator.client import Client, AsyncClient
with Client("http://127.0.0.1:8000", api_key) as c:
    arkit = c.animate("speech.wav", format="arkit").output      # ArkitAnimation: names, fps, frames (T, 52)

async with AsyncClient(url, api_key) as c:
    async for frame in c.stream(samples, outputs=["arkit"]):    # live, over /v1/stream
        frame.arkit
"""

from .api import AsyncClient, Client
from .errors import ApiError, ImitatorError, JobFailed, StreamError
from .retry import RetryPolicy
from .stream import Frame, Stream, StreamEnd, StreamHeader
from .types import Animation, AnimationResult, ArkitAnimation, Character, Job, LiveLinkTable, Profile, VisemeAnimation

__all__ = [
    "Client",
    "AsyncClient",
    "RetryPolicy",
    "ApiError",
    "ImitatorError",
    "JobFailed",
    "StreamError",
    "Profile",
    "Job",
    "Animation",
    "Character",
    "AnimationResult",
    "ArkitAnimation",
    "VisemeAnimation",
    "LiveLinkTable",
    "Frame",
    "Stream",
    "StreamHeader",
    "StreamEnd",
]
