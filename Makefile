# Two commands set everything up on a fresh machine:
#   make demo   create .venv, install, run the main job
#   make test   create .venv, install, run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# A CPU build of torch is installed first: any other torch spec pulls several GB of CUDA wheels.
TORCH_SPEC ?= torch==2.13.0
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export SDL_VIDEODRIVER ?= dummy
export WANDB_MODE ?= offline

.PHONY: install demo picture test docs study demo-study curves lint format bench bench-reward bench-checkpoint bench-render bench-collection check-core check-precision check-precision-branches clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[all,dev]"
	touch $@

install: $(BIN)/.installed

demo: install
	$(BIN)/python recipes/pebble_aug.py --config-name demo

picture: install
	$(BIN)/python scripts/augmentation_picture.py --out docs/img/augmentation.png

test: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet --site-dir site
	$(BIN)/python -m pytest

docs: install
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

# Issue 13's reward-recovery study on the three domains (episodes rendered once into
# runs/recovery/cache; finished cells are kept), then its CSVs and figures into docs/:
# the oracle at every budget (and the distractor test), then on the two MuJoCo domains the
# noisy teacher at the headline budgets (what fits this CPU: docs/results.md).
RECOVERY_DOMAINS := mountaincar sweep_into quadruped_walk
NOISY := teachers=[mistake] budgets=[200,1000] distractor.budgets=[]
study: install
	$(BIN)/python recipes/quadruped_behaviours.py
	for d in $(RECOVERY_DOMAINS); do \
		$(BIN)/python recipes/reward_recovery.py --config-name recovery_$$d || exit 1; \
		if [ $$d != mountaincar ]; then \
			$(BIN)/python recipes/reward_recovery.py --config-name recovery_$$d $(NOISY) || exit 1; fi; \
		cp runs/recovery/$$d/results.csv docs/data/reward_recovery_$$d.csv; \
		cp runs/recovery/$$d/summary.csv docs/data/reward_recovery_$${d}_summary.csv; \
		cp runs/recovery/$$d/tables.md docs/data/reward_recovery_$${d}_tables.md; \
		cp runs/recovery/$$d/reward_recovery.png docs/img/reward_recovery_$$d.png; \
		cp runs/recovery/$$d/returns.png docs/img/returns_$$d.png; \
		if [ -f runs/recovery/$$d/distractor.csv ]; then \
			cp runs/recovery/$$d/distractor.csv docs/data/distractor_$${d}_issue13.csv; fi; \
	done

# The demo's comparison (docs/results.md): Hydra multirun, two jobs at a time; finished
# runs are skipped, so the same command resumes. Then collect and plot (rliable).
SEEDS10 := 0,1,2,3,4,5,6,7,8,9
SEEDS5 := 0,1,2,3,4
STUDY := $(BIN)/python recipes/pebble_aug.py --config-name demo_study -m
demo-study: install
	$(STUDY) arm=aug_moving,pebble seed=$(SEEDS10)
	$(STUDY) arm=aug_static,sac_true seed=$(SEEDS5)
	$(STUDY) arm=aug_moving,pebble teacher.preset=oracle seed=$(SEEDS5)
	$(STUDY) arm=constant_cost,aug_moving_all_ties seed=$(SEEDS10)
	$(BIN)/python recipes/learning_curves.py runs/demo_study

# The figures and tables again from the committed CSVs (docs/data/demo_*.csv; demo_20k_*:
# the previous setting, 20000 frames on pygame frames, every arm).
curves: install
	$(BIN)/python recipes/learning_curves.py
	$(BIN)/python recipes/learning_curves.py --prefix demo_20k
	$(BIN)/python recipes/learning_curves.py --prefix demo_controls

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

format: install
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

check-core: install
	PYTHON=$(PYTHON) TORCH_SPEC="$(TORCH_SPEC)" bash scripts/check_core_install.sh

bench: install
	$(BIN)/python benchmarks/augment.py

bench-reward: install
	$(BIN)/python benchmarks/reward.py

# precision="auto" under the kernels of an AVX2-only CPU (oneDNN and ATen limited to AVX2):
# exits 1 if auto picks a precision 1.5x slower than the other (CI runs it).
check-precision: install
	ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 $(BIN)/python benchmarks/reward.py --quick --check

# The tests of every precision branch again, with this machine's native-bf16 answer
# flipped (TORCHRL_PREF_NATIVE_BF16): an AVX2-only CPU runs the branch of native bf16 (and
# of every bf16 GPU), emulated, and a bf16 CPU the float32-only one. CI runs it.
PRECISION_TESTS := tests/modules/test_precision.py tests/feedback/test_relabel.py tests/transforms/test_learned_reward.py \
	tests/modules/test_reward.py tests/feedback/test_reward_trainer.py tests/feedback/test_queries.py tests/feedback/test_scores.py
check-precision-branches: install
	TORCHRL_PREF_NATIVE_BF16=$$($(BIN)/python -c "from torchrl_pref.modules.precision import \
	hardware_bf16; print(0 if hardware_bf16('cpu') else 1)") $(BIN)/python -m pytest -q \
	$(PRECISION_TESTS) torchrl_pref/modules torchrl_pref/feedback \
	tests/recipes/test_pebble_aug.py::test_a_resume_runs_the_precision_its_run_chose

bench-collection: install
	$(BIN)/python benchmarks/collection.py --csv docs/data/collection_bench.csv \
		--markdown docs/data/collection_bench.md

bench-render: install
	$(BIN)/python benchmarks/render.py --csv docs/data/render_bench.csv

bench-checkpoint: install
	$(BIN)/python benchmarks/checkpoint.py --full-once --csv docs/data/checkpoint_bench.csv \
		--markdown docs/data/checkpoint_bench.md

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache site
