"""The dispatch core: task records, eager start, the dispatch pass, live changes, start/stop."""
