"""Apps built on the control loop: evaluation (and, as they land, live, record and inspect)."""
