"""The worker process: parent handle, supervisor, child, live calls, statistics stream."""
