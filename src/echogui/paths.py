"""Where the shipped data lives, relative to the checkout (never an absolute machine path)."""

from __future__ import annotations

from pathlib import Path

# src/echogui/paths.py -> repository root is two levels above the package directory.
PACKAGE_DIR = Path(__file__).resolve().parent
REPO_ROOT = PACKAGE_DIR.parents[1]
RESOURCES_DIR = REPO_ROOT / "resources"
PHANTOMS_DIR = RESOURCES_DIR / "phantoms"
TEMPLATES_DIR = REPO_ROOT / "templates"
POPULATION_DIR = RESOURCES_DIR / "population"
