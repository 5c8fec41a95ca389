# srsa_jax: every job is a make target over the `srsa` CLI in the project's virtual environment.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SRSA := $(BIN)/srsa

TASK ?= round8-w12-d15-c0.50-f0.5
TASKS ?= procedural
ENVS ?=
STEPS ?=
MINUTES ?=
SEED ?= 0
REWARD ?= dense
INIT ?=
PRESET ?= gpu
OUT ?= runs/$(TASK)
LIBRARY ?= library
POLICY ?= $(OUT)
EPISODES ?= 100
EPOCHS ?= 1000
MEMBERS ?=
EXPERIMENT_PRESET ?= smoke
STAGE ?=
# the study takes an experiment preset; PRESET=gpu (make train's default) means procedural here
STUDY_PRESET = $(or $(filter test smoke full procedural,$(PRESET)),procedural)
WORK ?= runs/study-$(STUDY_PRESET)
# what study-export packs from WORK (PARTS=...: e.g. features/description.json instead of features, without the encoders)
STUDY_PARTS = $(or $(PARTS),stages transfer/transfer_matrix.* records fits features continual/*/state.json)
STUDY_STAGES := library matrix features fits retrieval adaptation continual library_size
comma := ,
STUDY_STAGE_ARG = $(subst $(eval) ,$(comma),$(strip $(or $(STAGE),all)))
STUDY_PY ?= $(BIN)/python
WAIT ?= 540
EXPORT ?=
BUDGET ?= 540
PER_TASK ?=
NAN_TASKS ?= all
NAN_STEPS ?=
SCRATCH_OUT ?= runs/automate-scratch
SCRATCH_TASKS ?=
PAUSE_AFTER ?=
LEARNER_MINUTES ?= 8
LEARNER_ONLY ?=
# pytest-xdist processes; a test file stays in one process, so its module fixtures compile once
TEST_WORKERS ?= 2
# optional dependencies `make install` adds: dev (tests, ruff); cluster (Ray, for srsa cluster run)
EXTRAS ?= dev

.PHONY: install test test-slow lint train eval render library transfer-matrix disassembly \
	features experiments study study-start study-wait study-export study-import bench-env bench-train bench-learner bench-iteration bench-compile bench-population bench-matrix bench-suite bench-scaling bench-nan bench-nan-pack nan-replay scripted-table decomposition-report \
	pair-count diagnose automate-scratch

install:  ## create .venv and install the package with its test tools (CPU jax) [EXTRAS=dev,cluster for Ray]
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[$(EXTRAS)]'

test:  ## ruff (lint and format), import-linter's layer contracts, then the CPU test suite (slow tests excluded), TEST_WORKERS processes; the 25 slowest listed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=25

test-slow:  ## the tests marked slow (env compiles on CPU take minutes each)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m slow

lint:
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

train:  ## make train TASK=<id> [ENVS= STEPS= MINUTES= SEED= REWARD=dense|sparse|automate INIT= PRESET=gpu|cpu-smoke]
	$(SRSA) train --task $(TASK) --preset $(PRESET) --seed $(SEED) --reward $(REWARD) \
		$(if $(ENVS),--envs $(ENVS)) $(if $(STEPS),--steps $(STEPS)) $(if $(MINUTES),--minutes $(MINUTES)) $(if $(INIT),--init $(INIT)) \
		--out $(OUT)

eval:  ## make eval TASK=<id> POLICY=<run dir> [EPISODES=]
	$(SRSA) eval --task $(TASK) --policy $(POLICY) --episodes $(EPISODES)

render:  ## make render TASK=<id> [POLICY=scripted|<run dir>]
	$(SRSA) render --task $(TASK) --policy $(if $(filter $(POLICY),$(OUT)),scripted,$(POLICY)) \
		--out docs/rollout-$(TASK).mp4 --png docs/rollout-$(TASK).png

library:  ## make library TASKS=<set> [EPOCHS= MEMBERS=]: the set's specialists as populations at the paper's epoch
	$(SRSA) library build --tasks $(TASKS) --preset paper --library $(LIBRARY) \
		$(if $(EPOCHS),--epochs $(EPOCHS)) $(if $(MEMBERS),--members $(MEMBERS))

automate-scratch:  ## AutoMate 01029, 01036, 01079 from scratch, 5 seeds, as one population [EPOCHS=1000 SCRATCH_OUT= PAUSE_AFTER=min MINUTES= SCRATCH_TASKS=01029: some of them, each set in a SCRATCH_OUT of its own, joining one record]; the same command continues a paused run
	$(BIN)/python -m srsa_jax.tools.automate_scratch --epochs $(EPOCHS) --out $(SCRATCH_OUT) \
		$(if $(SCRATCH_TASKS),--tasks $(SCRATCH_TASKS)) \
		$(if $(PAUSE_AFTER),--pause-after $(PAUSE_AFTER)) $(if $(MINUTES),--minutes $(MINUTES))

transfer-matrix:  ## make transfer-matrix TASKS=<set> [EPISODES=]
	$(SRSA) transfer-matrix --library $(LIBRARY) --targets $(TASKS) --episodes $(EPISODES)

disassembly:  ## scripted disassembly paths for the features
	$(SRSA) disassembly --tasks $(TASKS) --out datasets/disassembly

features:
	$(SRSA) features train --tasks $(TASKS) --dataset datasets/disassembly

experiments:  ## every paper experiment at EXPERIMENT_PRESET=test|smoke|full
	for e in retrieval adaptation ablations continual library_size; do \
		$(BIN)/python -m experiments.$$e --preset $(EXPERIMENT_PRESET) --out results/ || exit 1; done

study:  ## make study PRESET=procedural [STAGE=one or several of $(STUDY_STAGES), default all] [WORK= MINUTES= STUDY_OUT=results folder SET="KEY=VALUE ..."]: the staged SRSA study (exit 3: budget ran out, rerun)
	$(STUDY_PY) -m experiments.study --preset $(STUDY_PRESET) --stage $(STUDY_STAGE_ARG) \
		--work $(WORK) $(if $(MINUTES),--minutes $(MINUTES)) $(if $(STUDY_OUT),--out $(STUDY_OUT)) $(foreach s,$(SET),--set $(s))

study-start:  ## make study ... with no budget, detached (setsid) so that it outlives the command starting it: log WORK/study.log, pid WORK/study.pid [LANE=NAME: a second process beside it, WORK/study-NAME.log and .pid] [AFTER=STAGE: its stages after STAGE wait for STAGE's marker] [STUDY_PY=python where there is no .venv]
	@mkdir -p $(WORK)
	@run=$(WORK)/study$(if $(LANE),-$(LANE)); \
	if [ -f $$run.pid ] && kill -0 $$(cat $$run.pid) 2>/dev/null; then \
		echo "the study already runs (pid $$(cat $$run.pid), log $$run.log)"; else \
		setsid nohup $(STUDY_PY) -m experiments.study --preset $(STUDY_PRESET) --stage $(STUDY_STAGE_ARG) \
			--work $(WORK) --minutes 0 $(if $(AFTER),--after $(AFTER)) $(if $(STUDY_OUT),--out $(STUDY_OUT)) $(foreach s,$(SET),--set $(s)) >> $$run.log 2>&1 < /dev/null & echo $$! > $$run.pid; \
		echo "the study runs in the background (pid $$(cat $$run.pid), log $$run.log)"; fi

study-wait:  ## waits up to WAIT seconds (default 540) for the background study (every lane), then prints each log's last lines and whether it still runs
	@end=$$(( $$(date +%s) + $(WAIT) )); \
	while (for f in $(WORK)/study*.pid; do kill -0 $$(cat $$f) 2>/dev/null && exit 0; done; exit 1); \
		do [ $$(date +%s) -lt $$end ] || break; sleep 5; done; \
	for f in $(WORK)/study*.pid; do tail -n 20 $${f%.pid}.log; \
		if kill -0 $$(cat $$f) 2>/dev/null; then echo "$${f%.pid} still runs (pid $$(cat $$f))"; \
		else echo "$${f%.pid} has ended"; fi; done; ls $(WORK)/stages 2>/dev/null || true

study-export:  ## the study's small hand-off, EXPORT= (default WORK/handoff.tar.xz): stage markers, the matrix, task records, fits, encoders, the continual runs' states (PARTS= to choose), results (STUDY_OUT or results/PRESET, as results/PRESET; STUDY_OUT=none: no results); not the library, paths or checkpoints. Over 15 MiB it is split into EXPORT.part0, .part1, ... (a GPU call returns files of at most 16 MiB)
	@out=$(or $(EXPORT),$(WORK)/handoff.tar.xz); rm -f $$out $$out.part*; \
	res=$$(realpath -e $(or $(STUDY_OUT),results/$(STUDY_PRESET)) 2>/dev/null); \
	link=$$(mktemp -d); mkdir $$link/results; [ -z "$$res" ] || ln -s $$res $$link/results/$(STUDY_PRESET); \
	tar -chJf $$out --ignore-failed-read --warning=no-file-changed -C $(WORK) \
		$$(cd $(WORK) && ls -d $(STUDY_PARTS) 2>/dev/null) \
		$${res:+-C $$link results/$(STUDY_PRESET)}; rc=$$?; rm -rf $$link; \
	[ $$rc -le 1 ] || { echo "study-export: tar failed ($$rc); $$out is not a hand-off" >&2; rm -f $$out; exit 1; }; \
	if [ $$(stat -c %s $$out) -gt 15728640 ]; then split -b 15M -d -a 1 $$out $$out.part && rm $$out; fi; \
	ls -l $$out* | awk '{print "wrote " $$NF " (" $$5 " bytes)"}'

study-import:  ## unpacks a hand-off of study-export, IMPORT= (the file, or the first of its .part files' name without .partN), into WORK (the results folder into the repository)
	@in=$(IMPORT); [ -n "$$in" ] || { echo "study-import: name the hand-off with IMPORT=FILE" >&2; exit 2; }; \
	if [ -f "$$in" ]; then files="$$in"; elif [ -f "$$in.part0" ]; then files="$$in.part*"; \
	else echo "study-import: $$in (or $$in.part0) is missing: write it with make study-export" >&2; exit 2; fi; \
	mkdir -p $(WORK) && tmp=$$(mktemp -d) && cat $$files | tar -xJf - -C $$tmp || exit 1; \
	for d in $$tmp/*; do case $$(basename $$d) in runs|results) cp -r $$d $(CURDIR)/;; *) cp -r $$d $(WORK)/;; esac; done; \
	rm -rf $$tmp; echo "imported $$in into $(WORK)"

bench-env:
	$(BIN)/python -m srsa_jax.tools.env_bench

bench-train:
	$(BIN)/python -m srsa_jax.tools.train_bench

bench-learner:  ## learner samples/s (point mass: solo 4096/16384, 64 x 256 population, f32 and bf16) and procedural training env steps/s within LEARNER_MINUTES, to results/bench/learner.{json,md} [LEARNER_ONLY=point-mass,procedural,easy-task]
	$(BIN)/python -m srsa_jax.tools.learner_bench --out results/bench --minutes $(LEARNER_MINUTES) \
		$(if $(LEARNER_ONLY),--only $(LEARNER_ONLY))

bench-iteration:  ## one training iteration of the 117 x 256 procedural population phase by phase (rollout, GAE, PPO, SIL, whole, evaluation) to results/bench/iteration-profile.{json,md}
	$(BIN)/python -m srsa_jax.tools.iteration_profile --tasks procedural --members 117 \
		--envs-per-member 256 --json results/bench/iteration-profile.json

bench-compile:  ## the 117 x 256 procedural population's first training iteration with envs.kinematics against mjx.kinematics to results/bench/compile-bench.{json,md}
	$(BIN)/python -m srsa_jax.tools.compile_bench --tasks procedural --members 117 --out results/bench

bench-population:  ## 117 procedural members x 256 envs against one 4096-env run: env steps/s, compile, memory
	$(BIN)/python -m srsa_jax.tools.population_bench --tasks procedural --envs-per-member 256 \
		--solo-envs 4096 --json results/bench/population.json

bench-matrix:
	$(BIN)/python -m srsa_jax.tools.transfer_bench

bench-suite:  ## the benchmarks of docs/benchmarks.md in one run within BUDGET seconds (gpu plan on a GPU, else cpu)
	$(BIN)/python -m srsa_jax.tools.bench_suite --budget $(BUDGET) --out runs/bench-suite

bench-nan:  ## random actions on all 217 tasks (NAN_TASKS=procedural on a CPU): NaN count and deepest penetration to results/bench/nan-sweep.json [NAN_STEPS=]
	$(BIN)/python -m srsa_jax.tools.nan_sweep --tasks $(NAN_TASKS) $(if $(NAN_STEPS),--steps $(NAN_STEPS)) --out results/bench

NAN_GROUP ?= automate
nan-replay:  ## the deepest env-episode that results/bench/nan-sweep.json lists, rerun alone step by step: its deep steps and their geom pairs [NAN_GROUP=procedural]
	$(BIN)/python -m srsa_jax.tools.nan_replay --record results/bench/nan-sweep.json --group $(NAN_GROUP)

NAN_PACK ?= automate-pack
NAN_AUTOMATE_DIR ?= $(or $(SRSA_AUTOMATE_DIR),../shared/automate)
bench-nan-pack:  ## the AutoMate assemblies and their convex pieces as two tar.xz in NAN_PACK (automate-pack) for one GPU call of bench-nan; decomposes the missing ones on this CPU first [NAN_AUTOMATE_DIR=]
	$(BIN)/python -m srsa_jax.tools.nan_sweep --tasks all --build-only --automate-dir $(NAN_AUTOMATE_DIR) --cache $(NAN_PACK)/cache
	tar -cJf $(NAN_PACK)/automate.tar.xz -C $(NAN_AUTOMATE_DIR) .
	tar -cJf $(NAN_PACK)/pieces.tar.xz -C $(NAN_PACK)/cache automate
	@ls -l $(NAN_PACK)/*.tar.xz | awk '{print "wrote " $$NF " (" $$5 " bytes)"}'

bench-scaling:  ## learner and transfer-matrix throughput on 1, 2, 4, 8 local GPUs
	$(BIN)/python -m srsa_jax.tools.scaling_bench --markdown scaling.md

scripted-table:  ## scripted insertion success per task of TASKS [PER_TASK=1: one env a task, for AutoMate]
	$(BIN)/python -m envs.scripted --tasks $(TASKS) --episodes 16 $(if $(PER_TASK),--per-task)

diagnose:  ## why scripted insertions of TASKS fail: each episode's outcome, plug spin, contacts [PER_TASK=1]
	$(BIN)/python -m srsa_jax.tools.diagnose --tasks $(TASKS) --episodes 16 $(if $(PER_TASK),--per-task)

pair-count:  ## plug x socket pairs within their contact margin per env and step, for TASKS
	$(BIN)/python -m srsa_jax.tools.pair_count --tasks $(TASKS)

decomposition-report:
	$(BIN)/python -m srsa_jax.tasks.report --source all --out docs/decomposition.md
