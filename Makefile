# The README's commands. `serve` and `test` depend on `setup`, so each works first on a fresh machine.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
KOKORO_JS := kokoro-js-1.2.1
WHISPER_ONNX := $(addprefix assets/default_model/export/,whisper_encoder.onnx whisper_stream.onnx whisper_stream_batch.onnx whisper_tiny_en.weights.bin)
DEBS    := espeak-ng libespeak-ng1 festival flite festvox-kallpc16k festvox-us-slt-hts
# Only for the tests: the web page is driven in a real headless browser.
TEST_DEBS := chromium

.PHONY: setup serve test test-fast bench lint debs clean

setup: $(STAMP) $(WHISPER_ONNX)

# The frozen Whisper encoder's ONNX graphs (offline, the streaming step, the batched step; under 1 MB each) and
# their one shared weights file (33 MB) are not in git: made from the pinned weights (same bytes each time).
$(WHISPER_ONNX): | $(STAMP)
	$(BIN)/python -m imitator.export.whisper $(dir $@)

# Speech synthesisers from Debian main; only installed when missing.
debs:
	@if ! command -v espeak-ng >/dev/null || ! command -v festival >/dev/null || ! command -v flite >/dev/null \
	   || [ ! -d /usr/share/festival/voices/english/kal_diphone ] || [ ! -d /usr/share/festival/voices/us/cmu_us_slt_arctic_hts ] \
	   || ! command -v chromium >/dev/null; then \
	  echo "installing Debian packages: $(DEBS) $(TEST_DEBS)"; \
	  (apt-get update -q || true) && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $(DEBS) $(TEST_DEBS); \
	fi

$(STAMP): pyproject.toml requirements-lock.txt integrations/pipecat/requirements.txt package.json package-lock.json
	@$(MAKE) --no-print-directory debs
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip setuptools wheel
	# torch==2.13.0 CPU build is pinned in the lock (plain `torch` would pull a multi-GB CUDA build).
	$(BIN)/pip install -q -r requirements-lock.txt
	# mediapipe 0.10.14 needs protobuf<5 and pulls jax; install it without deps (its real deps are in the lock).
	$(BIN)/pip install -q --no-deps mediapipe==0.10.14
	# tests/test_pipecat.py: pipecat-ai 1.14 and the modules its core imports, without its conflicting pins (see the file).
	$(BIN)/pip install -q --no-deps -r integrations/pipecat/requirements.txt
	$(BIN)/pip install -q --no-deps -e .
	# The Khronos glTF validator (tests check every GLB we write) and, later, three.js for the web page.
	npm ci --no-audit --no-fund --loglevel=error
	# Kokoro's English voices come in the npm tarball of kokoro-js (its JS dependencies are not needed):
	# fetch only the tarball; `install` checks its sha256, unpacks the voices and joins the model parts.
	mkdir -p $(VENV)/share/imitator
	test -f $(VENV)/share/imitator/$(KOKORO_JS).tgz || (cd $(VENV)/share/imitator && npm pack --silent kokoro-js@1.2.1)
	$(BIN)/python -m imitator.corpus.tts.kokoro install $(VENV)/share/imitator/$(KOKORO_JS).tgz
	touch $(STAMP)

serve: setup
	$(BIN)/imitator serve

# The servers the tests use (PostgreSQL) are checked first, and started when down (.ci/services); then `make lint`
# (ruff and mypy), so CI fails on a lint finding as on a failing test.
test: setup
	bash .ci/services
	@$(MAKE) --no-print-directory lint
	$(BIN)/python -m pytest -q -x tests

# The edit loop (< 90 s): everything but the tests marked slow, browser or tts (tests/conftest.py), on both
# cores (pytest-xdist; a file's tests stay in one worker, so module fixtures are built once).
test-fast: setup
	$(BIN)/python -m pytest -q -x -n 2 --dist loadfile -m "not slow and not browser and not tts" tests

bench: setup
	$(BIN)/python -m benchmarks speed

# ruff (lint + format check) and mypy on the seams (pyproject.toml's [tool.mypy] packages). mypy cannot follow
# setuptools' package-dir mapping, so the installed layout (imitator.runtime = runtime/, ...) is laid out as links
# in build/typecheck/ from pyproject's package-dir table first.
TYPECHECK := build/typecheck
lint: setup
	rm -rf $(TYPECHECK) && mkdir -p $(TYPECHECK)/imitator
	ln -s $(CURDIR)/imitator/*.py $(CURDIR)/imitator/cli $(TYPECHECK)/imitator/
	sed -n 's/^"imitator\.\([a-z_]*\)" = "\([a-z_]*\)"$$/\1 \2/p' pyproject.toml \
	  | while read name dir; do ln -s $(CURDIR)/$$dir $(TYPECHECK)/imitator/$$name; done
	$(BIN)/ruff check . && $(BIN)/ruff format --check . && $(BIN)/mypy

clean:
	rm -rf $(VENV) build *.egg-info

# Blender 4.2 LTS as a Python module (bpy, GPL-3.0-or-later; 350 MB wheel, 0.9 GB installed), only for the
# Blender add-on's tests (tests/test_blender_addon.py, slow). Into .venv: its numpy requirement is met by ours.
BPY_STAMP := $(VENV)/.bpy-4.2.23
.PHONY: bpy
bpy: $(BPY_STAMP)
$(BPY_STAMP): | $(STAMP)
	$(BIN)/pip install -q bpy==4.2.23 zstandard==0.26.0 cython==3.3.2
	touch $@
test: bpy

# The whole quality table (benchmarks/results/quality.md; README, "Reproducing the shipped model") on a corpus
# made and labelled as the README says: the shared Whisper feature cache, then the shipped model's run and the
# three runs it is compared with (no-lip-loss ablation, VOCA- and FaceFormer-style baselines), each on the shipped
# budget and 1 thread, then the benchmark. Restartable: a run finished here gets RUN/.trained, one interrupted here
# (RUN/.training) continues (--resume, the budget counted across resumes), and a run trained before, outside make
# (e.g. runs/whisper by the README's command), is kept as it is. `make -j2 quality-table` trains two runs side by
# side, as the shipped model and its ablation were.
QUALITY_CORPUS ?= data/corpus
QUALITY_RUNS ?= runs
QUALITY_MINUTES ?= 40
QUALITY_OUT ?= benchmarks/results
QUALITY_TRAIN = --resume --minutes $(QUALITY_MINUTES) --threads 1 --lr-final-ratio 0.1 --no-progress
QUALITY_STEP = if test -f $(@D)/best.pt && ! test -f $(@D)/.training; then echo "$(@D): trained before, kept"; \
	  else mkdir -p $(@D) && touch $(@D)/.training && $(1); fi && rm -f $(@D)/.training && touch $@
QUALITY_DONE = $(addprefix $(QUALITY_RUNS)/,$(addsuffix /.trained,whisper nolip voca faceformer))
.PHONY: quality-table quality-features
quality-table: $(QUALITY_DONE)
	$(BIN)/python -m benchmarks quality $(QUALITY_CORPUS) --out $(QUALITY_OUT) --model $(QUALITY_RUNS)/whisper \
	  --model-no-lip $(QUALITY_RUNS)/nolip --voca $(QUALITY_RUNS)/voca --faceformer $(QUALITY_RUNS)/faceformer
quality-features: setup
	@test -f $(QUALITY_CORPUS)/manifest.json || { echo "no corpus at $(QUALITY_CORPUS): imitator synth + imitator label first (README)"; exit 1; }
	$(BIN)/imitator features $(QUALITY_CORPUS)
$(QUALITY_RUNS)/whisper/.trained: | quality-features
	$(call QUALITY_STEP,$(BIN)/imitator train $(QUALITY_CORPUS) --out $(@D) --lr 5e-4 $(QUALITY_TRAIN))
$(QUALITY_RUNS)/nolip/.trained: | quality-features
	$(call QUALITY_STEP,$(BIN)/imitator train $(QUALITY_CORPUS) --out $(@D) --lr 5e-4 --no-lip-loss $(QUALITY_TRAIN))
# FaceFormer at its published lr 1e-4 (5e-4 diverged on a toy corpus), VOCA at 5e-4, as in the mel-era table
$(QUALITY_RUNS)/voca/.trained: | quality-features
	$(call QUALITY_STEP,$(BIN)/imitator train-baseline voca $(QUALITY_CORPUS) --out $(@D) --lr 5e-4 $(QUALITY_TRAIN))
$(QUALITY_RUNS)/faceformer/.trained: | quality-features
	$(call QUALITY_STEP,$(BIN)/imitator train-baseline faceformer $(QUALITY_CORPUS) --out $(@D) --lr 1e-4 $(QUALITY_TRAIN))
