# The README's two commands: `make demo` (set up + main job) and `make test` (set up + tests).
# `make test-sitl`: the truck's tests against a real ArduPilot Rover (SITL binary).
.PHONY: setup demo test lint test-sitl

ROOT := $(dir $(abspath $(lastword $(MAKEFILE_LIST))))
ARDUPILOT_SITL_BIN ?= $(abspath $(ROOT)../shared/ardupilot/bin/ardurover)

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/lerobot-cil demo

lint: setup
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

# The tests in parallel, a process per core (at most 8: each holds ~1 GB), handed out in batches:
# by module (--dist loadscope) the longest modules ended alone (502 s against 330 s on 2 cores),
# which costs more than the module fixtures a split module builds twice. Then the truck's
# real-time tests on their own, whether or not the first part passed: two at a time (each mostly
# sleeps), then the ones that record video through LeRobot's CLIs one at a time.
test: lint
	.venv/bin/python -m pytest -n auto --maxprocesses=8 -m "not slow and not sitl and not realtime"; \
	parallel=$$?; \
	CIL_REALTIME_WORKERS=2 .venv/bin/python -m pytest -n 2 -m "realtime and not realtime_alone and not slow and not sitl"; \
	paired=$$?; \
	.venv/bin/python -m pytest -n 0 -m "realtime_alone and not slow and not sitl"; \
	alone=$$?; \
	exit $$(( parallel | paired | alone ))

test-sitl: setup
	@test -x "$(ARDUPILOT_SITL_BIN)" || { echo "test-sitl: no ArduPilot Rover SITL binary at $(ARDUPILOT_SITL_BIN): set ARDUPILOT_SITL_BIN (../shared/ardupilot/README.md builds one)" >&2; exit 1; }
	ARDUPILOT_SITL_BIN="$(ARDUPILOT_SITL_BIN)" .venv/bin/python -m pytest -m sitl
