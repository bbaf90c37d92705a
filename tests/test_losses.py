import math

import pytest
import torch

from pyg_gorela.losses import (
    GoRelaLoss,
    goal_candidate_index,
    goal_focal_loss,
    goal_offset_loss,
    goal_softmax,
    trajectory_loss,
)


def candidates(sizes, seed=0):
    gen = torch.Generator().manual_seed(seed)
    agent_index = torch.cat([torch.full((n,), a, dtype=torch.long) for a, n in enumerate(sizes)])
    perm = torch.randperm(agent_index.numel(), generator=gen)  # unsorted
    agent_index = agent_index[perm]
    logits = 3 * torch.randn(agent_index.numel(), generator=gen)
    return logits, agent_index


def pick_targets(agent_index, P, missing=(), seed=0):
    gen = torch.Generator().manual_seed(seed)
    target = torch.full((P,), -1, dtype=torch.long)
    for a in range(P):
        own = (agent_index == a).nonzero().view(-1)
        if a not in missing and own.numel():
            target[a] = own[torch.randint(own.numel(), (1,), generator=gen)]
    return target


def softmax_focal_reference(logits, agent_index, target, gamma):
    terms = []
    for a, t in enumerate(target.tolist()):
        if t < 0:
            continue
        own = (agent_index == a).nonzero().view(-1).tolist()
        z = [logits[m].item() for m in own]
        p = math.exp(logits[t].item()) / sum(math.exp(v) for v in z)
        terms.append(-((1 - p) ** gamma) * math.log(p))
    return sum(terms) / len(terms)


def sigmoid_focal_reference(logits, agent_index, target, gamma, alpha=None):
    total, count = 0.0, 0
    for a, t in enumerate(target.tolist()):
        if t < 0:
            continue
        count += 1
        for m in (agent_index == a).nonzero().view(-1).tolist():
            s = 1 / (1 + math.exp(-logits[m].item()))
            q = s if m == t else 1 - s
            w = 1.0 if alpha is None else (alpha if m == t else 1 - alpha)
            total += -w * (1 - q) ** gamma * math.log(q)
    return total / count


@pytest.mark.parametrize('gamma', [0.0, 2.0])
def test_softmax_focal_matches_reference(gamma):
    logits, agent_index = candidates([5, 1, 8, 3], seed=1)
    target = pick_targets(agent_index, 4, missing=(3,))
    loss = goal_focal_loss(logits, agent_index, target, gamma=gamma)
    ref = softmax_focal_reference(logits, agent_index, target, gamma)
    assert loss.item() == pytest.approx(ref, rel=1e-5)
    if gamma == 0.0:  # plain cross-entropy per agent
        ce = []
        for a in range(3):
            own = (agent_index == a).nonzero().view(-1)
            pos = (own == target[a]).nonzero().view(-1)
            ce.append(torch.nn.functional.cross_entropy(logits[own][None], pos))
        assert loss.item() == pytest.approx(torch.stack(ce).mean().item(), rel=1e-5)


@pytest.mark.parametrize('alpha', [None, 0.25])
def test_sigmoid_focal_matches_reference(alpha):
    logits, agent_index = candidates([4, 6, 2], seed=2)
    target = pick_targets(agent_index, 3, missing=(1,))
    loss = goal_focal_loss(logits, agent_index, target, mode='sigmoid', alpha=alpha)
    ref = sigmoid_focal_reference(logits, agent_index, target, 2.0, alpha)
    assert loss.item() == pytest.approx(ref, rel=1e-5)


def test_focal_ignores_unsupervised_agents_and_focuses():
    logits, agent_index = candidates([5, 5], seed=3)
    target = pick_targets(agent_index, 2)
    only0 = target.clone()
    only0[1] = -1
    loss0 = goal_focal_loss(logits, agent_index, only0)
    # Changing the logits of an ignored agent changes nothing.
    other = logits.clone()
    other[agent_index == 1] += torch.randn(5)
    assert goal_focal_loss(other, agent_index, only0).item() == pytest.approx(loss0.item())
    # A confident, correct agent contributes (much) less than under CE.
    easy = logits.clone()
    easy[target[0]] = logits.max() + 4.0
    focal = goal_focal_loss(easy, agent_index, only0).item()
    ce = goal_focal_loss(easy, agent_index, only0, gamma=0.0).item()
    assert 0 < focal < 1e-2 * ce


def test_focal_gradients_and_degenerate_cases():
    logits, agent_index = candidates([3, 1, 4], seed=4)
    logits.requires_grad_(True)
    target = pick_targets(agent_index, 3)
    loss = goal_focal_loss(logits, agent_index, target)
    loss.backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    # The single-candidate agent has p = 1: zero loss, zero (not NaN) gradient.
    single = (agent_index == 1).nonzero().item()
    assert logits.grad[single].item() == 0.0
    # Gradient agrees with finite differences.
    check = logits.detach().double().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda z: goal_focal_loss(z, agent_index, target), (check,))
    for mode in ('softmax', 'sigmoid'):
        z = logits.detach().clone().requires_grad_(True)
        none = torch.full((3,), -1, dtype=torch.long)
        loss = goal_focal_loss(z, agent_index, none, mode=mode)
        assert loss.item() == 0.0 and loss.requires_grad
        loss.backward()
        assert torch.equal(z.grad, torch.zeros_like(z))
    # An agent with only one candidate, alone in the batch.
    z = torch.tensor([5.0], requires_grad=True)
    loss = goal_focal_loss(z, torch.tensor([0]), torch.tensor([0]))
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(z.grad).all()
    # Huge logits stay finite.
    z = torch.tensor([1e4, -1e4, 0.0], requires_grad=True)
    loss = goal_focal_loss(z, torch.tensor([0, 0, 0]), torch.tensor([1]))
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(z.grad).all()


def test_focal_bad_inputs():
    logits, agent_index = candidates([3, 2], seed=5)
    target = pick_targets(agent_index, 2)
    wrong = target.flip(0)  # each points to the other agent's candidate
    with pytest.raises(ValueError, match="another agent"):
        goal_focal_loss(logits, agent_index, wrong)
    with pytest.raises(ValueError, match="'target'"):
        goal_focal_loss(logits, agent_index, torch.tensor([0, 99]))
    with pytest.raises(TypeError, match="'target'"):
        goal_focal_loss(logits, agent_index, target.float())
    with pytest.raises(ValueError, match="'agent_index'"):
        goal_focal_loss(logits, agent_index[:-1], target)
    with pytest.raises(ValueError, match="'logits' contains NaN"):
        goal_focal_loss(logits.clone().fill_(float('nan')), agent_index, target)
    with pytest.raises(ValueError, match="'mode'"):
        goal_focal_loss(logits, agent_index, target, mode='hinge')


def test_goal_softmax_sums_to_one_per_agent():
    logits, agent_index = candidates([3, 1, 4], seed=6)
    p = goal_softmax(logits, agent_index)
    sums = torch.zeros(3).index_add_(0, agent_index, p)
    assert torch.allclose(sums, torch.ones(3))


def test_goal_offset_loss():
    offset = torch.tensor([[0.0, 0.0], [1.0, 2.0], [5.0, 5.0], [0.5, 0.5]], requires_grad=True)
    target = torch.tensor([1, -1, 3])
    target_offset = torch.tensor([[1.5, 0.0], [9.0, 9.0], [0.5, 0.5]])
    loss = goal_offset_loss(offset, target, target_offset)

    def huber(x):
        return 0.5 * x * x if abs(x) < 1 else abs(x) - 0.5

    ref = (huber(-0.5) + huber(2.0) + huber(0.0) + huber(0.0)) / 4
    assert loss.item() == pytest.approx(ref)
    loss.backward()
    # Only the target candidates get a gradient.
    assert torch.equal(offset.grad[[0, 2]], torch.zeros(2, 2))
    assert offset.grad[1].abs().sum() > 0
    none = goal_offset_loss(offset, torch.tensor([-1, -1, -1]), target_offset)
    assert none.item() == 0.0 and none.requires_grad
    with pytest.raises(ValueError, match="'target_offset'"):
        goal_offset_loss(offset, target, target_offset[:2])


def test_trajectory_loss_masks_and_weights_agents_equally():
    gen = torch.Generator().manual_seed(7)
    pred = torch.randn(3, 4, 2, generator=gen, requires_grad=True)
    target = torch.randn(3, 4, 2, generator=gen)
    valid = torch.tensor([[True, True, True, True], [True, False, False, False], [True, True, True, True]])
    mask = torch.tensor([True, True, False])
    target = torch.where(valid[..., None], target, float('nan'))  # padding
    loss = trajectory_loss(pred, target, mask, valid)
    h = torch.nn.functional.huber_loss
    ref = 0.5 * (h(pred[0], target[0]) + h(pred[1, :1], target[1, :1]))
    assert loss.item() == pytest.approx(ref.item(), rel=1e-6)
    loss.backward()
    assert torch.isfinite(pred.grad).all()
    assert torch.equal(pred.grad[2], torch.zeros(4, 2))  # masked agent
    assert torch.equal(pred.grad[1, 1:], torch.zeros(3, 2))  # invalid steps
    # No supervised agent: exact zero with a grad path.
    zero = trajectory_loss(pred, target, torch.zeros(3, dtype=torch.bool))
    assert zero.item() == 0.0 and zero.requires_grad
    with pytest.raises(ValueError, match="'mask'"):
        trajectory_loss(pred, target, mask[:2])
    with pytest.raises(ValueError, match="contains NaN"):
        trajectory_loss(pred, target, mask)  # NaN targets at "valid" steps


def test_goal_candidate_index():
    # Two agents, each with a copy of lane nodes 0..3 (agent 1's unsorted).
    candidate_node = torch.tensor([0, 1, 2, 3, 3, 2, 1, 0])
    agent_index = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])
    out = goal_candidate_index(torch.tensor([2, 0]), candidate_node, agent_index)
    assert out.tolist() == [2, 7]
    out = goal_candidate_index(torch.tensor([-1, 9]), candidate_node, agent_index)
    assert out.tolist() == [-1, -1]


def test_gorela_loss_combines_terms():
    logits, agent_index = candidates([4, 3, 5], seed=8)
    offset = torch.randn(logits.numel(), 2)
    target = pick_targets(agent_index, 3)
    target_offset = torch.randn(3, 2)
    traj, traj_t = torch.randn(3, 6, 2), torch.randn(3, 6, 2)
    supervise = torch.tensor([True, False, True])
    fn = GoRelaLoss(cls_weight=1.0, reg_weight=2.0, traj_weight=0.5)
    out = fn(logits, offset, agent_index, target, target_offset, traj, traj_t, supervise)
    assert set(out) == {'goal_cls', 'goal_reg', 'traj', 'total'}
    masked = torch.where(supervise, target, -1)
    assert out['goal_cls'].item() == pytest.approx(goal_focal_loss(logits, agent_index, masked).item())
    assert out['goal_reg'].item() == pytest.approx(goal_offset_loss(offset, masked, target_offset).item())
    assert out['traj'].item() == pytest.approx(trajectory_loss(traj, traj_t, supervise).item())
    assert out['total'].item() == pytest.approx(
        out['goal_cls'].item() + 2 * out['goal_reg'].item() + 0.5 * out['traj'].item()
    )
    default = GoRelaLoss()(logits, offset, agent_index, target, target_offset, traj, traj_t)
    assert default['total'].item() == pytest.approx(sum(default[k].item() for k in ('goal_cls', 'goal_reg', 'traj')))
    assert 'GoRelaLoss' in str(fn)
