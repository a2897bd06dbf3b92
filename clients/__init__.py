"""Clients for CAM plugins: the Python client, printctl, G-code import and the browser monitor."""
