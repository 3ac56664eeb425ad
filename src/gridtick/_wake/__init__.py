"""The wake: clocks, the master timer, triggers, loop congestion and the jitter knobs."""
