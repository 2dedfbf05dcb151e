"""Test-suite root: ``tests.helpers`` holds the shared helpers (paths, oracles, toy data)."""
