"""Video enrolment: face tracking of a talking-head video into the model topology (numpy + PyAV +
mediapipe; never torch). `tracking.video.track_video` is the entry point. Synthetic talking videos with
known ground truth, for tests and benchmarks, are made by `harness/video_fixture.py` (not installed)."""
