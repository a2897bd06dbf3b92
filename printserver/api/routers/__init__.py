"""One router per resource; each route is a thin translation to a `Spooler` operation."""
