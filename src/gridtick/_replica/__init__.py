"""Replicas (one run per slot across a service's processes and hosts): see ``coordinator``."""
