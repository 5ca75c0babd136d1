# Two seeds of the zero-cost affine smoke test in one vmapped call: the seconds-long
# check of rsajax.sweep and of benchmarks/bench_sweep_speed.py.
members: [affine_test.yaml]
seeds: [0, 1]
