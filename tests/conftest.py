"""Suite-wide settings: JAX on the CPU, 64-bit off, deterministic hypothesis profile."""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One compilation cache on disk for the run, shared with the server processes the tests
# start: a program compiled once (1-3 s each on two cores) is read back in every later
# module (``jax.clear_caches`` below drops the in-memory copies) and in every server that
# compiles it again. A fresh folder per run, so every run compiles what it runs once.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _compilation_cache = tempfile.mkdtemp(prefix="basil-jax-cache-")
    atexit.register(shutil.rmtree, _compilation_cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _compilation_cache
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
# No warm-up compile of every hosted agent at each app start, in process or in a server
# process: on two cores it competed with the tests for a core for tens of seconds per start,
# and a stopping app waited for it. ``test_svc_executor`` runs the warm-up itself.
os.environ.setdefault("BASIL_WARM_UP", "false")

from hypothesis import settings  # noqa: E402

settings.register_profile("basil", max_examples=25, deadline=None, derandomize=True)
settings.load_profile("basil")


# --- databases: every storage test runs on SQLite and, when CI provides one, PostgreSQL ---
import pytest  # noqa: E402

from benchmarks.server_process import scratch_postgres_database  # noqa: E402

POSTGRES_URL = os.environ.get("BASIL_TEST_POSTGRES_URL")
DATABASES = ["sqlite"] + (["postgresql"] if POSTGRES_URL else [])


@pytest.fixture(params=DATABASES)
def database_url(request, tmp_path):
    """A URL of an empty database: a SQLite file, or a fresh PostgreSQL database."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'basil.db'}"
        return
    with scratch_postgres_database(POSTGRES_URL) as url:
        yield url


# --- compiled programs: released after every test module ---
import jax  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Every XLA executable the suite compiles holds memory mappings until its jit cache
    lets it go; kept for the whole run they passed the kernel's per-process limit
    (``vm.max_map_count``, 65530) and a later compile crashed with a segfault."""
    yield
    jax.clear_caches()
