"""Table II, Table I and the DriverSensor evaluation: replaying cache frames through the planner, the
methods compared, the statistics over the training split, reports and figures (docs/architecture.md)."""
