# Two entry points for users: `make demo` and `make test`. Both create/reuse .venv.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint unit install clean eval-report

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[server,ray,dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/s2stream demo

lint: $(STAMP)
	$(BIN)/ruff check service drivers model replay recipes tests bench research
	$(BIN)/ruff format --check service drivers model replay recipes tests bench research
	$(BIN)/mypy

unit: $(STAMP)
	HYPOTHESIS_PROFILE=ci $(BIN)/pytest -q

test: lint unit

# The model card's evaluation report (bench/eval_report.py; resumable: finished runs are skipped).
CHECKPOINTS ?= checkpoints
DATA ?= ../shared/data/mocap
EVAL_OUT ?= eval
HISTORY ?= $(wildcard $(CHECKPOINTS)/*history.jsonl $(CHECKPOINTS)/*/*history.jsonl \
  $(CHECKPOINTS)/*/*/history.jsonl)
EVAL_ARGS ?=
eval-report: $(STAMP)
	$(BIN)/python bench/eval_report.py --checkpoints $(CHECKPOINTS) \
	  --bandai $(DATA)/bandai-namco-1 $(DATA)/bandai-namco-2 --cmu $(DATA)/cmu-02 \
	  --out $(EVAL_OUT) --history $(HISTORY) $(EVAL_ARGS)

# Training on a GPU machine (docs/training.md, "On a GPU"): the mocap cache packed small enough
# to travel with the working tree (build/gpu is git-ignored), and the command to run there, which
# needs only a python with torch and numpy (no .venv). GPU_RUN is the run folder (run the same
# command again to continue); GPU_ARGS go to `python -m model.train_gpu`.
PACK_CACHE ?= /tmp/s2cache
GPU_RUN ?= runs/gpu
GPU_ARGS ?=
.PHONY: gpu-pack train-gpu
gpu-pack: $(STAMP)
	$(BIN)/python -m model.pack --cache $(PACK_CACHE) --out build/gpu/pack.npz

train-gpu:
	bench/gpu_train.sh $(GPU_RUN) $(GPU_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
