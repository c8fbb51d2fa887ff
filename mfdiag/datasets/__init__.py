"""Plants, references, faults, scenarios and the closed-loop simulator."""
