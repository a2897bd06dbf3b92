"""The pure motion core: no I/O, no clock, no globals. The dry run, the tests and the real-time
worker all run this same code.

The package imports none of its modules: the server takes only `run_state` from it, and the
S-curve's compiled kernels (numba, about 1 s and 150 MB to load) stay in the processes that step."""
