"""GoRela's numbers stay what they were: forecasts, losses and gradients of
every variant against a stored float64 reference (see reference_outputs.py
for what it holds and how it was made)."""

import pytest
import torch

from reference_outputs import CASES, PATH, reference_batch, reference_outputs


@pytest.fixture(scope="module")
def stored():
    return torch.load(PATH, weights_only=True)


@pytest.fixture(scope="module")
def batch():
    return reference_batch()


@pytest.mark.parametrize("name", sorted(CASES))
def test_outputs_equal_the_stored_reference(name, stored, batch):
    expected = stored[name]
    out = reference_outputs(name, batch)
    exact = dict(atol=1e-10, rtol=0)
    torch.testing.assert_close(out["trajectories"], expected["trajectories"], **exact)
    torch.testing.assert_close(out["probabilities"], expected["probabilities"], **exact)
    assert sorted(out["losses"]) == sorted(expected["losses"])
    for part, value in expected["losses"].items():
        torch.testing.assert_close(out["losses"][part], value, **exact)
    assert out["parameter_names"] == expected["parameter_names"]
    torch.testing.assert_close(out["grad_probes"], expected["grad_probes"], **exact)
