"""What the tests and the benchmarks both build on (not installed; the repository root is on their path):
synthetic corpora and random runs, the synthetic talking-face videos with known ground truth, real fleet
processes, and test audio. It imports the product (``imitator.*``) and never ``tests`` or ``benchmarks``
(tests/test_import_rules.py)."""
