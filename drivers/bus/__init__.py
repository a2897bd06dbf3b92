"""The drive bus: simulated EtherCAT master, CiA 402 drives and servo models, and the facade the worker uses."""
