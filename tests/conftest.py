"""Suite-wide set-up for running the tests in parallel (``pytest -n 2``, pytest-xdist; see Makefile).

- Each xdist worker gets its own default artefact cache (``DDBENCH_CACHE``) unless the caller set one,
  so two workers never train or collect the same cache entry at once; a test that names its own cache
  (``--cache`` or its own ``DDBENCH_CACHE``) is unaffected.
- Tests marked ``heavy`` (minutes each) are scheduled first, so that the workers finish together
  instead of one worker starting the longest test last.
"""

from __future__ import annotations

import os


def pytest_configure(config):
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker and "DDBENCH_CACHE" not in os.environ:
        os.environ["DDBENCH_CACHE"] = os.path.join(".ddbench-cache", f"xdist-{worker}")


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.get_closest_marker("heavy") is None)   # stable: heavy ones first
