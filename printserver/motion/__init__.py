"""The pure motion core: no I/O, no clock, no globals. The dry run, the tests and the real-time
worker all run this same code."""
