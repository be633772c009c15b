"""Suite-wide set-up for running the tests in parallel (``pytest -n 2``, pytest-xdist; see Makefile).

Layout: ``tests/unit/`` checks one module's behaviour in process (a Dryden sample's σ, a bootstrap's
coverage, an import map); ``tests/integration/`` goes through what a user runs: the CLI, task matrices,
closed-loop flights, training and evaluation, the wheel, the HTML report in a browser. Shared helpers
(``fake_plugins.py``, ``synthetic.py``) and stored reference data (``data/``) sit here, beside this file,
which puts this folder on ``sys.path`` for both.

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
