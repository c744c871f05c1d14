"""Test-wide settings: in CI (CI=true) hypothesis draws the same examples every run."""
import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, deadline=None)
if os.environ.get("CI"):
    settings.load_profile("ci")
