import math

import pytest
import torch

from pyg_gorela.models.goal_sampler import greedy_goal_sample, topk_goal_sample


def random_candidates(sizes, seed=0, extent=12.0):
    gen = torch.Generator().manual_seed(seed)
    agent_index = torch.cat([torch.full((n,), a, dtype=torch.long) for a, n in enumerate(sizes)])
    perm = torch.randperm(agent_index.numel(), generator=gen)
    agent_index = agent_index[perm]  # unsorted on purpose
    pos = extent * torch.rand(agent_index.numel(), 2, generator=gen)
    logits = 2 * torch.randn(agent_index.numel(), generator=gen)
    prob = torch.zeros_like(logits)
    for a in range(len(sizes)):
        own = agent_index == a
        prob[own] = torch.softmax(logits[own], 0)
    return prob, pos, agent_index


def greedy_reference(prob, pos, agent_index, K, gamma, nu, tau):
    """Plain Python, one agent at a time, straight from the paper's text."""
    P = int(agent_index.max()) + 1
    out_index, out_prob = [], []
    for a in range(P):
        cand = [m for m in range(prob.numel()) if agent_index[m] == a]
        weight = {m: prob[m].item() for m in cand}
        picks = []
        for _ in range(K):
            if not weight:
                break
            best = max(weight, key=lambda m: (weight[m], -m))  # first on ties
            picks.append(best)
            c = pos[best]
            for m in list(weight):
                d = math.dist(pos[m].tolist(), c.tolist())
                if m == best or d < gamma:
                    del weight[m]
                elif d < nu:
                    weight[m] /= tau
        raw = [prob[m].item() for m in picks]
        probs = [r / sum(raw) for r in raw] + [0.0] * (K - len(picks))
        picks = picks + [picks[-1]] * (K - len(picks))
        out_index.append(picks)
        out_prob.append(probs)
    return torch.tensor(out_index), torch.tensor(out_prob)


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_greedy_matches_reference(seed):
    sizes = [30, 1, 4, 17, 6, 60]
    prob, pos, agent_index = random_candidates(sizes, seed=seed)
    index, goal, p = greedy_goal_sample(prob, pos, agent_index)
    ref_index, ref_prob = greedy_reference(prob, pos, agent_index, 6, 2.0, 4.0, 10.0)
    assert index.shape == (6, 6) and goal.shape == (6, 6, 2) and p.shape == (6, 6)
    assert torch.equal(index, ref_index)
    assert torch.allclose(p, ref_prob, atol=1e-6)
    assert torch.equal(goal, pos[index])
    assert torch.equal(agent_index[index], torch.arange(6)[:, None].expand(6, 6))
    assert torch.allclose(p.sum(-1), torch.ones(6))
    # Other radii and factors, including no removal and a strong penalty.
    for gamma, nu, tau in [(0.0, 3.0, 100.0), (5.0, 5.0, 1.0)]:
        index, _, p = greedy_goal_sample(prob, pos, agent_index, 4, gamma, nu, tau)
        ref_index, ref_prob = greedy_reference(prob, pos, agent_index, 4, gamma, nu, tau)
        assert torch.equal(index, ref_index)
        assert torch.allclose(p, ref_prob, atol=1e-6)


def test_greedy_goals_are_apart_and_differ_from_topk():
    prob, pos, agent_index = random_candidates([80, 80, 80], seed=3, extent=8.0)
    index, goal, p = greedy_goal_sample(prob, pos, agent_index)
    for a in range(3):
        real = p[a] > 0
        g = goal[a][real]
        d = torch.cdist(g, g) + 1e9 * torch.eye(g.size(0))
        assert d.min() >= 2.0
    t_index, _, t_prob = topk_goal_sample(prob, pos, agent_index)
    assert not torch.equal(index, t_index)  # dense candidates: diversity matters
    # The greedy sampler's first pick is the most probable candidate.
    assert torch.equal(index[:, 0], t_index[:, 0])


def test_topk_matches_sort_and_pads():
    prob, pos, agent_index = random_candidates([10, 3, 1], seed=4)
    index, goal, p = topk_goal_sample(prob, pos, agent_index, num_goals=5)
    for a, n in enumerate([10, 3, 1]):
        own = (agent_index == a).nonzero().view(-1)
        best = own[prob[own].argsort(descending=True, stable=True)][:5]
        k = best.numel()
        assert torch.equal(index[a, :k], best)
        assert torch.equal(index[a, k:], best[-1].expand(5 - k))  # repeats
        assert torch.allclose(p[a, :k], prob[best] / prob[best].sum())
        assert torch.equal(p[a, k:], torch.zeros(5 - k))
    assert torch.allclose(p.sum(-1), torch.ones(3))
    assert torch.equal(goal, pos[index])


def test_runs_out_of_candidates():
    # Agent 0: five candidates within 1 m of each other: one goal, then 0s.
    pos = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [0.3, 0.3], [0.1, 0.0]] + [[10.0, 0.0], [20.0, 0.0]])
    prob = torch.tensor([0.1, 0.4, 0.2, 0.2, 0.1, 0.5, 0.5])
    agent_index = torch.tensor([0, 0, 0, 0, 0, 1, 1])
    index, goal, p = greedy_goal_sample(prob, pos, agent_index, num_goals=3)
    assert index[0].tolist() == [1, 1, 1]
    assert p[0].tolist() == [1.0, 0.0, 0.0]
    assert index[1].tolist() == [5, 6, 6]  # tie: the first candidate
    assert p[1].tolist() == [0.5, 0.5, 0.0]
    assert torch.equal(goal[1, 2], pos[6])


@pytest.mark.parametrize("sample", [greedy_goal_sample, topk_goal_sample])
def test_no_agents(sample):
    for num_agents in (0, None):
        index, goal, prob = sample(
            torch.zeros(0), torch.zeros(0, 2), torch.zeros(0, dtype=torch.long), 6, num_agents=num_agents
        )
        assert index.shape == prob.shape == (0, 6) and goal.shape == (0, 6, 2)


def test_deterministic_and_order_free():
    prob, pos, agent_index = random_candidates([20, 9, 33], seed=5)
    first = greedy_goal_sample(prob, pos, agent_index)
    second = greedy_goal_sample(prob, pos, agent_index)
    for x, y in zip(first, second):
        assert torch.equal(x, y)
    # Permuting the candidates permutes the returned indices only (no ties
    # among random probabilities).
    perm = torch.randperm(prob.numel(), generator=torch.Generator().manual_seed(6))
    index, goal, p = greedy_goal_sample(prob[perm], pos[perm], agent_index[perm])
    assert torch.equal(perm[index], first[0])
    assert torch.equal(goal, first[1]) and torch.allclose(p, first[2])


def test_probabilities_and_gradients():
    prob, pos, agent_index = random_candidates([7, 12], seed=7)
    scale = torch.ones_like(prob, requires_grad=True)
    _, _, p = greedy_goal_sample(prob * scale, pos, agent_index)
    assert torch.allclose(p.sum(-1), torch.ones(2))
    p[:, 0].sum().backward()
    assert torch.isfinite(scale.grad).all() and scale.grad.abs().sum() > 0
    # All-zero probabilities: the picks share the mass uniformly.
    _, _, p = greedy_goal_sample(torch.zeros(7), pos[:7], torch.zeros(7, dtype=torch.long), num_goals=2)
    assert torch.allclose(p, torch.full((1, 2), 0.5))


def test_bad_inputs():
    prob, pos, agent_index = random_candidates([3, 3], seed=8)
    with pytest.raises(ValueError, match="'pos'"):
        greedy_goal_sample(prob, pos[:, :1], agent_index)
    with pytest.raises(ValueError, match="'prob'"):
        greedy_goal_sample(-prob, pos, agent_index)
    with pytest.raises(ValueError, match="'prob'"):
        greedy_goal_sample(prob.clone().fill_(float('nan')), pos, agent_index)
    with pytest.raises(ValueError, match='agent 2 has no goal candidates'):
        greedy_goal_sample(prob, pos, agent_index, num_agents=3)
    with pytest.raises(ValueError, match="'num_goals'"):
        topk_goal_sample(prob, pos, agent_index, num_goals=0)
    with pytest.raises(ValueError, match="'agent_index'"):
        greedy_goal_sample(prob, pos, agent_index.float())
