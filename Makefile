# The commands a newcomer needs (see README.md).
.PHONY: setup demo test test-fast fuzz bench

setup:
	bash scripts/setup.sh

demo: setup
	.venv/bin/flope demo out/demo

# the whole suite (what .ci/run runs)
test:
	bash scripts/setup.sh --test
	bash scripts/test.sh

# the tests not marked slow (about 4 minutes on 2 cores)
test-fast:
	bash scripts/setup.sh --test
	bash scripts/test.sh -m "not slow"

# the readers' fuzz suite at 10 000 cases per reader (about 7 minutes on 2 cores)
fuzz:
	bash scripts/setup.sh --test
	FLOPE_FUZZ=long bash scripts/test.sh -s tests/test_fuzz_scene_readers.py tests/test_fuzz_bop_reader.py

bench: setup
	.venv/bin/python benchmarks/bench_render.py --quick
