# Two commands for a newcomer: `make demo` runs the main job, `make test` runs the tests.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-all lint model families clean install

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (binpick needs Python >= 3.11)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev,train,robot]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/binpick run --config config/demo.toml --print-targets

# `make test`: ruff, mypy on daemon/ and the fast tests, one test file per core (under 2 minutes). `make test-all`,
# what CI runs: the same checks, then every test one at a time, the soak, load, fuzz, browser and long end-to-end
# ones (marked slow) too, so that nothing else shares the cores their time bounds count on.
PYTEST_ARGS ?= -m "not slow" -n auto --dist loadfile
test-all: PYTEST_ARGS =
test-all: test
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/mypy
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

# Reproduce the shipped model from scratch: generate the data, train (about 45 + 10 min on 2 cores, the second stage the 10), export, evaluate.
# A model for cells where colour contrast can vanish (black or grey bins, dim light) adds `--colour-dropout 0.3`
# to `binpick train` (docs/train-your-own-parts.md); the shipped model is trained without it.
DATA ?= data
model: $(STAMP)
	$(BIN)/binpick synth --out $(DATA)/train_paper --frames 2500 --seed 1000 --preset paper --workers 2
	$(BIN)/binpick synth --out $(DATA)/train_random --frames 1500 --seed 2000 --preset random --workers 2
	$(BIN)/binpick synth --out $(DATA)/val_paper --frames 100 --seed 3000 --preset paper --workers 2
	$(BIN)/binpick synth --out $(DATA)/test_paper --frames 200 --seed 7777 --preset paper --workers 2
	$(BIN)/binpick train --data $(DATA)/train_paper $(DATA)/train_random --val $(DATA)/val_paper \
	    --out runs/shipped --epochs 14 --batch-size 16 --seed 1 --max-minutes 55 --height-channel --quality-focal
	$(BIN)/binpick train-rebox --data $(DATA)/train_paper $(DATA)/train_random --val $(DATA)/val_paper \
	    --out runs/shipped_rebox --steps 3000 --seed 1
	$(BIN)/binpick export --checkpoint runs/shipped/last.pt --rebox runs/shipped_rebox/rebox.pt \
	    --out models/binpick-pens --calib $(DATA)/train_paper --calib-images 128 --name binpick-pens
	$(BIN)/binpick eval --dataset $(DATA)/test_paper --model models/binpick-pens.int8.onnx \
	    --json runs/shipped/eval_test.json --plots runs/shipped/plots --update-card

# How the shipped model does on each family of cells (bins, light, pens, cameras, clutter): 21 generated sets of
# 500 frames, one table (docs/families.md), each set's figures also in the model card. About half an hour on 2
# cores; the sets are kept under $(DATA)/families.
families: $(STAMP)
	$(BIN)/binpick families --data $(DATA)/families --table docs/families.md --frames 500 --seed 50000 --update-card

# The results table (docs/results.md, and its accuracy table in the README): the shipped model, int8 and fp32, on
# two fresh generated test sets (seeds never used in training) and, when ../shared/real is beside the clone, on the
# real frame of the paper's cell; the cycle timed with `binpick bench`. The sets are kept under $(DATA)/results.
# 1000 frames per set: int8 against fp32 on the same 1000 frames is the precision check (int8 AP11 at most 0.01
# below fp32 at every threshold). RESULTS_FRAMES=N makes smaller sets for a quick look (the frames column says so).
.PHONY: results
REAL ?= ../shared/real/paper_scene_1
RESULTS_FRAMES ?= 1000
RESULTS := $(DATA)/results
FP32 := models/binpick-pens.onnx
HAVE_REAL = $(wildcard $(REAL)/recording.json)
results: $(STAMP)
	$(BIN)/binpick synth --out $(RESULTS)/test_paper --frames $(RESULTS_FRAMES) --seed 7777 --preset paper --workers 2
	$(BIN)/binpick synth --out $(RESULTS)/test2_paper --frames $(RESULTS_FRAMES) --seed 9999 --preset paper --workers 2
	$(BIN)/binpick eval --dataset $(RESULTS)/test_paper --json $(RESULTS)/test.int8.json
	$(BIN)/binpick eval --dataset $(RESULTS)/test_paper --model $(FP32) --json $(RESULTS)/test.fp32.json
	$(BIN)/binpick eval --dataset $(RESULTS)/test_paper --pose-method paper --json $(RESULTS)/test.paper_pose.json
	$(BIN)/binpick eval --dataset $(RESULTS)/test2_paper --json $(RESULTS)/test2.int8.json
	$(if $(HAVE_REAL),$(BIN)/binpick eval --dataset $(REAL) --json $(RESULTS)/real.int8.json)
	$(BIN)/binpick bench --dataset $(RESULTS)/test_paper --json $(RESULTS)/bench.int8.json
	$(BIN)/binpick bench --dataset $(RESULTS)/test_paper --model $(FP32) --json $(RESULTS)/bench.fp32.json
	$(BIN)/binpick report --out docs/results.md --readme README.md \
	    --eval 'test set seed 7777 (int8)=$(RESULTS)/test.int8.json' \
	    --eval 'test set seed 7777 (fp32)=$(RESULTS)/test.fp32.json' \
	    --eval 'test set seed 7777 (int8, paper pose method)=$(RESULTS)/test.paper_pose.json' \
	    --eval 'second test set seed 9999 (int8)=$(RESULTS)/test2.int8.json' \
	    $(if $(HAVE_REAL),--eval 'real frame of the paper cell (int8)=$(RESULTS)/real.int8.json') \
	    --bench 'int8=$(RESULTS)/bench.int8.json' --bench 'fp32=$(RESULTS)/bench.fp32.json'

# The pictures of docs/your-parts.md (docs/images/your-parts/), made by the tools: generated scenes of the part
# specs, and the AA-cell model of its "From a spec to a model" (AA_RUN: its training run, with plots/ from
# `binpick eval --plots`; AA_MODEL) with its curves, its detections and the labeller pre-filled by it (a headless
# chromium screenshot). A few seconds; nothing is trained. The recordings made on the way are kept under $(DATA).
.PHONY: your-parts-pictures
AA_RUN ?= runs/aa
AA_MODEL ?= models/aa.int8.onnx
your-parts-pictures: $(STAMP)
	$(BIN)/python scripts/your_parts_pictures.py --run $(AA_RUN) --plots $(AA_RUN)/plots --model $(AA_MODEL) \
	    --work $(DATA)/your-parts-pictures --out docs/images/your-parts

# Install on the cell PC (docs/deployment.md): the venv under $(PREFIX) (no PyTorch), the systemd units, the udev
# rules and /etc/binpick/binpick.toml. `sudo make install`; DESTDIR=DIR stages the tree under DIR instead of /;
# EXTRAS=oak (or oak,realsense) adds the camera SDK.
PREFIX ?= /opt/binpick
install:
	PYTHON='$(PYTHON)' DESTDIR='$(DESTDIR)' PREFIX='$(PREFIX)' EXTRAS='$(EXTRAS)' sh scripts/install.sh

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info out
