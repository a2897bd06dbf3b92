"""Part Printer: a print server that makes machines behave like printers."""

__version__ = "0.1.0"
