.PHONY: check test bench

check:
	ruff check herd_core app tests bench reference_runs run_viewer.py
	pyright

test:
	python -m pytest -q

bench:
	python bench/bench_alpha_switch.py
