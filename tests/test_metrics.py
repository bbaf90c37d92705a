import math
import os

import numpy as np
import pytest
import torch

from pyg_gorela.metrics import ForecastMetrics, forecast_errors, select_modes, target_heading_from_trajectory


def random_inputs(P=7, K=6, T=12, seed=0, spread=3.0):
    gen = torch.Generator().manual_seed(seed)
    target = torch.cumsum(torch.randn(P, T, 2, generator=gen), dim=1)
    pred = target[:, None] + spread * torch.randn(P, K, T, 2, generator=gen)
    prob = torch.softmax(torch.randn(P, K, generator=gen), dim=-1)
    return pred, prob, target


# A plain numpy reference, one agent at a time, written from the definitions.
def numpy_reference(pred, prob, target, valid, ks, miss=2.0, heading=None):
    pred, prob, target = (x.double().numpy() for x in (pred, prob, target))
    valid = valid.numpy()
    out = {}
    count = 0
    for p in range(pred.shape[0]):
        if not valid[p, -1]:
            continue
        count += 1
        for k in ks:
            order = np.argsort(-prob[p], kind='stable')[:k]
            modes, probs = pred[p, order], prob[p, order]
            if k < prob.shape[1]:  # only a truncated mode set is renormalised
                probs = probs / probs.sum()
            err = np.sqrt(((modes - target[p]) ** 2).sum(-1))  # [k, T]
            fde = err[:, -1]
            ade = err[:, valid[p]].mean(-1)
            b = int(np.argmin(fde))
            vals = {
                f'minADE_{k}': ade[b],
                f'minFDE_{k}': fde[b],
                f'MR_{k}': float(fde.min() > miss),
                f'brier_minFDE_{k}': fde[b] + (1 - probs[b]) ** 2,
            }
            if heading is not None:
                e = modes[b, -1] - target[p, -1]
                h = np.array([math.cos(heading[p]), math.sin(heading[p])])
                ate = abs(e @ h)
                cte = abs(-e[0] * h[1] + e[1] * h[0])
                vals.update(
                    {
                        f'minATE_{k}': ate,
                        f'minCTE_{k}': cte,
                        f'brier_minATE_{k}': ate + (1 - probs[b]) ** 2,
                        f'brier_minCTE_{k}': cte + (1 - probs[b]) ** 2,
                        f'signed_ATE_{k}': e @ h,
                    }
                )
            for n, v in vals.items():
                out[n] = out.get(n, 0.0) + v
    return {n: v / count for n, v in out.items()}, count


def test_against_numpy_reference_with_mask():
    pred, prob, target = random_inputs(P=20, K=6, T=15, seed=1)
    gen = torch.Generator().manual_seed(2)
    valid = torch.rand(20, 15, generator=gen) > 0.3
    valid[:3, -1] = False
    valid[3:, -1] = True
    target = torch.where(valid[..., None], target, float('nan'))  # padding
    metrics = ForecastMetrics(ks=(1, 3, 6))
    metrics.update(pred, prob, target, valid)
    out = metrics.compute()
    ref, count = numpy_reference(pred, prob, target, valid, (1, 3, 6))
    assert out['num_agents'] == count == 17
    assert set(ref) == set(out) - {'num_agents'}
    for name, value in ref.items():
        assert out[name] == pytest.approx(value, abs=1e-9), name
    # K = 1: the most probable mode, whose renormalised probability is 1.
    assert out['brier_minFDE_1'] == pytest.approx(out['minFDE_1'])
    assert out['minFDE_1'] > out['minFDE_6']


def test_miss_rate_and_best_mode_by_endpoint():
    target = torch.zeros(1, 4, 2)
    target[0, :, 0] = torch.arange(1.0, 5.0)
    pred = torch.zeros(1, 2, 4, 2)
    pred[0, 0] = target[0]  # perfect path but ...
    pred[0, 0, -1, 1] = 3.0  # ... a 3 m endpoint error
    pred[0, 1] = target[0] + torch.tensor([0.0, 2.5])  # 2.5 m everywhere
    prob = torch.tensor([[0.7, 0.3]])
    vals, _ = forecast_errors(pred, prob, target, ks=(1, 2))
    # AV2: the best mode is the one with the smallest endpoint error (mode 1)
    # even though mode 0 has a smaller ADE.
    assert vals['minFDE_2'].item() == pytest.approx(2.5)
    assert vals['minADE_2'].item() == pytest.approx(2.5)
    assert vals['brier_minFDE_2'].item() == pytest.approx(2.5 + 0.7**2)
    assert vals['MR_2'].item() == 1.0
    assert vals['minFDE_1'].item() == pytest.approx(3.0)
    assert vals['minADE_1'].item() == pytest.approx(0.75)
    vals, _ = forecast_errors(pred, prob, target, ks=(2,), miss_threshold=2.6)
    assert vals['MR_2'].item() == 0.0


def test_along_cross_track():
    # Ground truth drives along +y; the endpoint is 3 m ahead, 1 m to the left.
    target = torch.zeros(1, 5, 2)
    target[0, :, 1] = torch.arange(5.0)
    pred = target[:, None].clone()
    pred[0, 0, -1] += torch.tensor([-1.0, 3.0])
    prob = torch.ones(1, 1)
    vals, _ = forecast_errors(pred, prob, target, ks=(1,), along_cross_track=True)
    assert vals['minATE_1'].item() == pytest.approx(3.0)
    assert vals['minCTE_1'].item() == pytest.approx(1.0)
    assert vals['brier_minATE_1'].item() == pytest.approx(3.0)
    assert vals['signed_ATE_1'].item() == pytest.approx(3.0)  # ahead of the truth
    heading = torch.tensor([0.0])  # override: along the x-axis instead
    vals, _ = forecast_errors(pred, prob, target, ks=(1,), along_cross_track=True, target_heading=heading)
    assert vals['minATE_1'].item() == pytest.approx(1.0)
    assert vals['signed_ATE_1'].item() == pytest.approx(-1.0)  # behind it along x
    assert vals['minCTE_1'].item() == pytest.approx(3.0)


def test_along_cross_track_random_against_reference():
    pred, prob, target = random_inputs(P=9, K=6, T=10, seed=3)
    valid = torch.ones(9, 10, dtype=torch.bool)
    heading = target_heading_from_trajectory(target, valid)
    yaw = torch.atan2(heading[:, 1], heading[:, 0])
    expect = torch.atan2(*(target[:, -1] - target[:, -2]).flip(-1).unbind(-1))
    assert torch.allclose(yaw, expect, atol=1e-6)
    metrics = ForecastMetrics(ks=(1, 6), along_cross_track=True)
    metrics.update(pred, prob, target, valid)
    out = metrics.compute()
    ref, _ = numpy_reference(pred, prob, target, valid, (1, 6), heading=yaw.double().numpy())
    for name, value in ref.items():
        assert out[name] == pytest.approx(value, abs=1e-6), name
    # ATE^2 + CTE^2 = FDE^2 per agent.
    vals, _ = forecast_errors(pred, prob, target, along_cross_track=True)
    assert torch.allclose(vals['minATE_6'] ** 2 + vals['minCTE_6'] ** 2, vals['minFDE_6'] ** 2)


def test_heading_skips_stationary_and_invalid_steps():
    target = torch.tensor(
        [
            [[0.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0]],
            [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
            [[0.0, 0.0], [1.0, 0.0], [9.0, 9.0], [1.0, 1.0]],
        ]
    )
    valid = torch.tensor([[True] * 4, [True] * 4, [True, True, False, True]])
    h = target_heading_from_trajectory(target, valid)
    assert torch.allclose(h, torch.tensor([[0.0, 1.0], [1.0, 0.0], [1.0, 0.0]]))


def test_accumulating_batches_equals_one_batch():
    pred, prob, target = random_inputs(P=30, K=6, T=8, seed=4)
    valid = torch.rand(30, 8, generator=torch.Generator().manual_seed(5)) > 0.2
    whole = ForecastMetrics(along_cross_track=True)
    whole.update(pred, prob, target, valid)
    parts = ForecastMetrics(along_cross_track=True)
    for sl in (slice(0, 4), slice(4, 21), slice(21, 30)):
        parts.update(pred[sl], prob[sl], target[sl], valid[sl])
    a, b = whole.compute(), parts.compute()
    assert a.keys() == b.keys()
    for name in a:
        assert a[name] == pytest.approx(b[name], rel=1e-12, abs=1e-12), name
    # Not the mean of per-batch means (the batches have different sizes).
    means = []
    for sl in (slice(0, 4), slice(4, 21), slice(21, 30)):
        m = ForecastMetrics()
        m.update(pred[sl], prob[sl], target[sl], valid[sl])
        means.append(m.compute()['minFDE_6'])
    assert abs(np.mean(means) - a['minFDE_6']) > 1e-6


def test_simulated_two_process_merge_and_reset():
    pred, prob, target = random_inputs(P=13, K=6, T=6, seed=6)
    whole = ForecastMetrics()
    whole.update(pred, prob, target)
    rank0, rank1 = ForecastMetrics(), ForecastMetrics()
    rank0.update(pred[:5], prob[:5], target[:5])
    rank1.update(pred[5:], prob[5:], target[5:])
    # What all_reduce(SUM) does to the state vectors:
    summed = rank0.state() + rank1.state()
    merged = ForecastMetrics()
    merged.load_state(summed)
    rank0.merge(rank1)
    for name, value in whole.compute().items():
        assert merged.compute()[name] == pytest.approx(value, rel=1e-12)
        assert rank0.compute()[name] == pytest.approx(value, rel=1e-12)
    merged.reset()
    with pytest.raises(RuntimeError, match='before any agent'):
        merged.compute()


DIST_SCRIPT = """
import sys
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from pyg_gorela.metrics import ForecastMetrics


def inputs():
    gen = torch.Generator().manual_seed(7)
    target = torch.cumsum(torch.randn(11, 6, 2, generator=gen), dim=1)
    pred = target[:, None] + 3 * torch.randn(11, 6, 6, 2, generator=gen)
    prob = torch.softmax(torch.randn(11, 6, generator=gen), dim=-1)
    return pred, prob, target


def worker(rank, init_file, result_file):
    dist.init_process_group('gloo', init_method='file://' + init_file,
                            rank=rank, world_size=2)
    try:
        pred, prob, target = inputs()
        sl = slice(0, 4) if rank == 0 else slice(4, 11)
        metrics = ForecastMetrics()
        metrics.update(pred[sl], prob[sl], target[sl])
        out = metrics.compute()  # all_reduce inside
        assert metrics.count.item() == (4 if rank == 0 else 7)  # state kept
        if rank == 0:
            torch.save(out, result_file)
    finally:
        dist.destroy_process_group()


if __name__ == '__main__':
    # Rank 0 runs here, rank 1 in one spawned child: two interpreters in all.
    child = mp.get_context('spawn').Process(target=worker,
                                            args=(1, sys.argv[1], sys.argv[2]))
    child.start()
    worker(0, sys.argv[1], sys.argv[2])
    child.join(timeout=100)
    assert child.exitcode == 0, child.exitcode
    pred, prob, target = inputs()
    whole = ForecastMetrics()
    whole.update(pred, prob, target)
    torch.save(whole.compute(), sys.argv[3])
"""


def test_real_two_process_gloo(tmp_path):
    if not torch.distributed.is_available():
        pytest.skip('torch.distributed is not available in this build')
    import subprocess
    import sys

    script = tmp_path / 'dist_metrics.py'
    script.write_text(DIST_SCRIPT)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, OMP_NUM_THREADS='1', PYTHONPATH=os.pathsep.join([repo, os.environ.get('PYTHONPATH', '')]))
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path / 'init'), str(tmp_path / 'out.pt'), str(tmp_path / 'whole.pt')],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out, whole = torch.load(tmp_path / 'out.pt'), torch.load(tmp_path / 'whole.pt')
    assert out.keys() == whole.keys()
    for name, value in whole.items():
        assert out[name] == pytest.approx(value, rel=1e-12), name


def test_select_modes_and_fewer_modes_than_k():
    pred, prob, target = random_inputs(P=4, K=6, T=5, seed=8)
    p2, q2 = select_modes(pred, prob, 2)
    assert p2.shape == (4, 2, 5, 2)
    assert torch.allclose(q2.sum(-1), torch.ones(4))
    top = prob.topk(2, dim=1).indices
    assert torch.equal(p2, pred.gather(1, top[..., None, None].expand(-1, -1, 5, 2)))
    # A single-mode forecaster evaluated at K = 6 uses its only mode.
    metrics = ForecastMetrics(ks=(1, 6))
    metrics.update(pred[:, :1], torch.ones(4, 1), target)
    out = metrics.compute()
    assert out['minFDE_1'] == out['minFDE_6']


def test_bad_inputs_raise():
    pred, prob, target = random_inputs(P=3, K=6, T=5)
    m = ForecastMetrics()
    with pytest.raises(ValueError, match="'pred'"):
        m.update(pred[..., 0], prob, target)
    with pytest.raises(ValueError, match="'prob'"):
        m.update(pred, prob[:, :5], target)
    with pytest.raises(ValueError, match="'target'"):
        m.update(pred, prob, target[:, :4])
    with pytest.raises(ValueError, match='sum to 1'):
        m.update(pred, prob * 0.9, target)
    with pytest.raises(ValueError, match=r'\[0, 1\]'):
        bad = prob.clone()
        bad[0, 0], bad[0, 1] = -0.1, bad[0, 1] + 0.1
        m.update(pred, bad, target)
    bad = pred.clone()
    bad[1, 2, 3, 0] = float('nan')
    with pytest.raises(ValueError, match="'pred' contains NaN"):
        m.update(bad, prob, target)
    bad = target.clone()
    bad[0, -1, 0] = float('inf')
    with pytest.raises(ValueError, match="'target' contains NaN"):
        m.update(pred, prob, bad)
    with pytest.raises(ValueError, match="'valid'"):
        m.update(pred, prob, target, torch.ones(3, 4, dtype=torch.bool))
    with pytest.raises(TypeError, match="'valid'"):
        m.update(pred, prob, target, torch.ones(3, 5))
    with pytest.raises(ValueError, match="'ks'"):
        ForecastMetrics(ks=(0, 6))
    assert m.count.item() == 0  # nothing was accumulated by failed updates


# --- cross-check against the av2 package (only where it is installed) ---------


def test_against_av2_reference():
    av2_metrics = pytest.importorskip(
        'av2.datasets.motion_forecasting.eval.metrics',
        reason='the av2 package is not installed (pip install av2); the '
        'numpy reference test above covers the same definitions',
    )
    for seed in range(3):
        pred, prob, target = random_inputs(P=25, K=6, T=60, seed=10 + seed, spread=3.0)
        metrics = ForecastMetrics(ks=(1, 6))
        metrics.update(pred, prob, target)
        out = metrics.compute()
        ref = {}
        for p in range(pred.shape[0]):
            for k in (1, 6):
                probs = prob[p].double().numpy()
                order = np.argsort(-probs, kind='stable')[:k]
                modes = pred[p].double().numpy()[order]
                probs = probs[order]
                if k < prob.shape[1]:
                    probs = probs / probs.sum()
                gt = target[p].double().numpy()
                fde = av2_metrics.compute_fde(modes, gt)
                best = int(np.argmin(fde))
                vals = {
                    f'minADE_{k}': av2_metrics.compute_ade(modes, gt)[best],
                    f'minFDE_{k}': fde[best],
                    f'MR_{k}': float(av2_metrics.compute_is_missed_prediction(modes, gt, 2.0).all()),
                    f'brier_minFDE_{k}': av2_metrics.compute_brier_fde(modes, gt, probs)[best],
                }
                for n, v in vals.items():
                    ref[n] = ref.get(n, 0.0) + v / pred.shape[0]
        for name, value in ref.items():
            assert out[name] == pytest.approx(value, abs=1e-6), name
        assert 0 < out['MR_6'] < 1  # both branches of the miss test occurred
