"""Shared test fixtures. Shared data is read from ../shared (never copied); tests that need
it skip with a clear reason when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SYMNET_SHARED", ROOT.parent / "shared"))
TLESS_MODELS = SHARED / "data" / "tless" / "models"
BOP_FIXTURE = SHARED / "data" / "bop_fixture"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def tless_models_dir() -> Path:
    if not (TLESS_MODELS / "models_info.json").is_file():
        pytest.skip(f"T-LESS models not found at {TLESS_MODELS} (shared data absent)")
    return TLESS_MODELS


@pytest.fixture(scope="session")
def bop_fixture_dir() -> Path:
    if not (BOP_FIXTURE / "tless" / "test_targets_bop19.json").is_file():
        pytest.skip(f"BOP fixture not found at {BOP_FIXTURE} (shared data absent)")
    return BOP_FIXTURE
