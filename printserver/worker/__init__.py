"""The real-time worker process: one per printer, running the motion core and the drive bus."""
