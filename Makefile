# The two commands a newcomer needs (see README.md).
.PHONY: setup demo test bench

setup:
	bash scripts/setup.sh

demo: setup
	.venv/bin/flope demo out/demo

test:
	bash scripts/setup.sh --test
	bash scripts/test.sh

bench: setup
	.venv/bin/python benchmarks/bench_render.py --quick
