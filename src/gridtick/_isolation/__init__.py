"""Isolation: the dispatch thread, the worker process and the shared process image."""
