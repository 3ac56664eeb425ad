"""The record: per-task telemetry and reports, statistics, histograms, drift, the event log."""
