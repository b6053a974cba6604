"""The machine learning of enrolment, apart from the service that runs it: a person's reference clips (meshes, or
videos tracked here) -> an adapted, exported profile.

* ``pipeline``: the clips a job adapts from, the adaptation settings of a job, and ``adapt_and_export`` (torch
  adaptation, then the profile's ONNX export), with the check that the new profile animates.
* ``video``: a video file -> tracked clip (tracking.video, the neutral face from a hold or estimated).

``service/worker.py`` runs these in its own process (signals, leases, job status); the benchmarks call them in
process. Importing this package loads numpy only: torch, OpenCV and mediapipe are imported where they are used.
"""
