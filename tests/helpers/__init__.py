"""Fixture builders imported by tests (not test modules)."""
