"""Video enrolment: face tracking of a talking-head video into the model topology (numpy + PyAV +
mediapipe; never torch). `tracking.video.track_video` is the entry point; `tracking.fixture` makes
synthetic talking videos with known ground truth for tests and benchmarks."""
