"""Puts tests/ on sys.path so every test module (tests/worlds/ included) can import helpers."""
