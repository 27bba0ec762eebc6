from __future__ import annotations

import os
from pathlib import Path

import pytest

# Tests must not fight over the two cores, nor reach any hub.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
REALDATA = REPO.parent / "shared" / "realdata"


def _session_folder(variable: str, name: str, tmp_path_factory):
    """``variable`` names a folder of the session's own, unless the caller set it."""
    if variable not in os.environ:
        os.environ[variable] = str(tmp_path_factory.mktemp(name))
        yield
        os.environ.pop(variable, None)
    else:
        yield


@pytest.fixture(scope="session", autouse=True)
def _stream_index_cache_of_the_session(tmp_path_factory):
    """Streams built with the default index cache write it here, not into the user's ~/.cache."""
    yield from _session_folder("DEFM_STREAM_CACHE", "stream-index", tmp_path_factory)


@pytest.fixture(scope="session", autouse=True)
def _embedding_cache_of_the_session(tmp_path_factory):
    """Embeddings loaded with the default cache (``curate``, the loader) are cached here, not in ~/.cache."""
    yield from _session_folder("DEFM_DATA_CACHE", "defm-data-cache", tmp_path_factory)


@pytest.fixture(scope="session")
def realdata() -> Path:
    if not REALDATA.exists():
        pytest.skip(f"real data not found at {REALDATA}")
    return REALDATA


def make_synthetic_set(root: Path, name: str, count: int, seed: int, **options) -> Path:
    """A small converted ``synthetic`` set (64×48 frames) at ``root/name``; an existing one is reused."""
    from defm_data.convert.engine import ConvertSpec, convert

    out = root / name
    if not out.exists():
        convert(ConvertSpec(source="synthetic", root=None, out=str(out),
                            options={"count": count, "seed": seed, "width": 64, "height": 48, **options}),
                progress=False)
    return out


@pytest.fixture(scope="session")
def synthetic_set():
    """:func:`make_synthetic_set`, for tests and fixtures that build small labelled sets."""
    return make_synthetic_set
