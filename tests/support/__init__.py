"""Helpers the tests share: fake hosts and services, blocked imports, judges of a run, packets."""
