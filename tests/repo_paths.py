"""Where the repository and its test tree are, for tests at any depth of tests/ (which mirrors the packages)."""
from pathlib import Path

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
