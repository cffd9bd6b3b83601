# Every target works on a fresh machine that has only python3: the virtual environment is
# created and filled on first use, and again whenever pyproject.toml changes.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-dev
DEMO   := out/demo
MODEL  := models/cropfollow-perception-sim-0.4.cfpkg
MODEL_KEY := models/cropfollow-dev.pub

.PHONY: test demo up bench lint format clean vendor flywheel-demo

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,server,sim,train]'
	touch $@

$(CHROMIUM):  # installed when missing, as root; otherwise say how
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y chromium; \
	else \
		echo "the browser tests (tests/frontend) need Debian's chromium at $(CHROMIUM):" >&2; \
		echo "  sudo apt-get update && sudo apt-get install -y chromium   (or run make test as root)" >&2; \
		exit 1; \
	fi

test: $(STAMP) $(CHROMIUM)  ## the tests (CPU, seconds each), the browser's too; slow ones are left to `make bench`
	$(BIN)/python -m pytest -m "not slow"

up: $(STAMP)  ## the fleet demo for people: server, sim robots, the app at the printed URL; Ctrl-C ends it
	$(BIN)/cropfollow sim fleet-demo --serve

demo: $(STAMP) $(CHROMIUM)  ## the main job, end to end on embedded defaults
	mkdir -p $(DEMO)
	$(BIN)/cropfollow camera default --out $(DEMO)/camera.json
	$(BIN)/cropfollow camera show $(DEMO)/camera.json
	$(BIN)/cropfollow gt synth --count 200 --noise-px 1 --seed 1 \
		--out $(DEMO)/annotations.jsonl --truth $(DEMO)/truth.csv
	$(BIN)/cropfollow label $(DEMO)/annotations.jsonl --camera $(DEMO)/camera.json \
		--out $(DEMO)/labels.csv
	$(BIN)/cropfollow gt figure --camera $(DEMO)/camera.json --out $(DEMO)/ground_truthing.png
	$(BIN)/cropfollow gt check --count 500 --noise-px 1 --seed 0
	$(BIN)/cropfollow sim preview --suite standard --out $(DEMO)/scenarios.png
	rm -rf $(DEMO)/dataset  # seed 7: fields the shipped model never trained on (it saw seed 0's)
	$(BIN)/cropfollow sim dataset --suite standard --count 400 --frames-per-run 50 --seed 7 \
		--out $(DEMO)/dataset
	$(BIN)/cropfollow label $(DEMO)/dataset/annotations.jsonl --camera $(DEMO)/camera.json \
		--out $(DEMO)/dataset/relabelled.csv
	$(BIN)/cropfollow model verify $(MODEL) --key $(MODEL_KEY)
	$(BIN)/cropfollow evaluate --model $(MODEL) --key $(MODEL_KEY) --data $(DEMO)/dataset \
		--split all --report $(DEMO)/perception
	$(BIN)/cropfollow sim run --scenario late-curved --perception model --model $(MODEL) \
		--key $(MODEL_KEY) --fps 20 --distance 20 --json $(DEMO)/closed-loop.json \
		--log $(DEMO)/closed-loop.mcap
	$(BIN)/cropfollow agent replay $(DEMO)/closed-loop.mcap
	# a second model version, made here: the shipped network recovered from its package,
	# fine-tuned one epoch on new fields (seed 21), exported, evaluated on the same held-out
	# frames as the shipped one, signed with a key made for this demo, with the shipped
	# package's one-row network beside it
	rm -rf $(DEMO)/finetune-data $(DEMO)/finetune $(DEMO)/finetune-export $(DEMO)/signer
	$(BIN)/cropfollow sim dataset --suite standard --count 640 --frames-per-run 40 --seed 21 \
		--out $(DEMO)/finetune-data
	$(BIN)/cropfollow model recover $(MODEL) --key $(MODEL_KEY) --data $(DEMO)/finetune-data \
		--out $(DEMO)/sim-0.4-recovered.pt
	$(BIN)/cropfollow train --data $(DEMO)/finetune-data --out $(DEMO)/finetune --model combined \
		--sigma --input-size 160x120 --epochs 1 --lr 1e-5 --precision fp32 \
		--init-checkpoint $(DEMO)/sim-0.4-recovered.pt
	$(BIN)/cropfollow model export --checkpoint $(DEMO)/finetune/best.pt \
		--data $(DEMO)/finetune-data --out $(DEMO)/finetune-export --int8-optional
	$(BIN)/cropfollow keys generate --out $(DEMO)/signer --name demo
	$(BIN)/cropfollow model pack --export $(DEMO)/finetune-export --key $(DEMO)/signer/demo.key \
		--version sim-0.4-ft1 --precision auto --one-row-from $(MODEL) --one-row-key $(MODEL_KEY) \
		--out $(DEMO)/sim-0.4-ft1.cfpkg
	$(BIN)/cropfollow evaluate --model $(DEMO)/sim-0.4-ft1.cfpkg --key $(DEMO)/signer/demo.pub \
		--data $(DEMO)/dataset --split all --report $(DEMO)/perception-ft1
	# the fleet: rows on the shipped model, then the second version rolled out through the
	# API (canary first, then the rest) while the robots drive on, then rows on what each runs
	$(BIN)/cropfollow sim fleet-demo --out $(DEMO)/fleet --robots 3 --runs 1 --row-length 20 \
		--rollout $(DEMO)/sim-0.4-ft1.cfpkg --rollout-key $(DEMO)/signer/demo.pub
	# the tablet app against the served fleet demo, in headless Chromium: look at them
	$(BIN)/cropfollow sim fleet-demo --serve --port 0 --out $(DEMO)/fleet-serve --screenshots $(DEMO)/ui
	@echo "demo outputs are in $(DEMO)/ (the app's screens in $(DEMO)/ui/)"

flywheel-demo: $(STAMP)  ## the data flywheel: clips → labels → dataset → fine-tune → canary → metrics
	$(BIN)/cropfollow sim flywheel-demo --out out/flywheel

bench: $(STAMP) $(CHROMIUM)  ## benchmarks and slow tests
	$(BIN)/cropfollow bench render
	$(BIN)/cropfollow bench label
	$(BIN)/cropfollow bench train
	$(BIN)/cropfollow bench control
	$(BIN)/cropfollow bench ingest
	$(BIN)/cropfollow bench ui
	$(BIN)/python -m pytest -m slow; rc=$$?; [ $$rc -eq 0 ] || [ $$rc -eq 5 ]

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache *.egg-info

vendor:  ## refresh frontend/vendor/ from the npm registry (needs npm; nothing else does)
	frontend/vendor/refresh.sh
