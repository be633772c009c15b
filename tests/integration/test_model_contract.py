"""One contract test over every registered residual model (built-ins and plugins): the check suite
that ships in the package, :func:`ddbench.testing.check_model` (shapes, checkpoint round trip,
determinism under a seed, beating the zero and mean predictors on a learnable synthetic residual,
one-line errors on bad input and bad checkpoints); see its module for what each check asserts."""

from __future__ import annotations

import pytest
import torch

from ddbench import registry
from ddbench.testing import check_model

torch.set_num_threads(1)


@pytest.mark.parametrize("name", registry.models.names())
def test_model_meets_the_contract(name):
    report = check_model(name)    # raises listing the failed checks
    assert [r.check for r in report.results if r.status == "pass"][:2] == ["fit", "shapes"]
