"""Mechanism drivers (kinematics and limits per machine kind) and the drive bus."""
