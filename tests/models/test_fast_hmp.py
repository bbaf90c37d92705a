"""The fast path through HeteroHMP (pyg_gorela.models.fast_hmp): its parts
and its shortcuts give the plain layer's values and gradients."""

import pytest
import torch
import torch.nn.functional as F
from torch_geometric.testing import get_random_edge_index
from torch_geometric.utils import scatter

from pyg_gorela.models.fast_hmp import RelationMessages, _update, edge_terms, fast_hmp, fused_message_max
from pyg_gorela.nn import HeteroHMP
from pyg_gorela.nn.hmp import HMPUpdate

from hmp_reference import EDGE_TYPES, make_scene, reference_update  # noqa: E402


@pytest.mark.parametrize("grad", [False, True])
def test_fast_hmp_equals_the_layer_with_gradients(grad):
    # The seam's contract: without shortcuts it is HeteroHMP.forward, values
    # and gradients, also on relations with fewer edges than source rows.
    torch.manual_seed(0)
    data = make_scene(torch.float64)
    for edge_type in EDGE_TYPES[:2]:
        data[edge_type].edge_index = data[edge_type].edge_index[:, :4]
        data[edge_type].edge_attr = data[edge_type].edge_attr[:4]
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4).double()
    params = list(layer.parameters())

    def run(forward):
        x = {t: v.clone().requires_grad_() for t, v in data.x_dict.items()}
        with torch.set_grad_enabled(grad):
            out = forward(x, data.edge_index_dict, data.edge_attr_dict)
        if not grad:
            return out, []
        loss = sum((v * v.detach().sin()).sum() for v in out.values())
        return out, torch.autograd.grad(loss, [*x.values(), *params])

    fast, fast_grads = run(lambda *a: fast_hmp(layer, *a))
    plain, plain_grads = run(layer)
    for t in plain:
        torch.testing.assert_close(fast[t], plain[t], atol=1e-12, rtol=0)
    for g, e in zip(fast_grads, plain_grads):
        torch.testing.assert_close(g, e, atol=1e-12, rtol=0)


def test_fast_hmp_refuses_relations_the_layer_does_not_know():
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4)
    typo = ("lane", "succesor_1", "lane")
    ei = {**data.edge_index_dict, typo: data[EDGE_TYPES[0]].edge_index}
    with pytest.raises(
        ValueError,
        match=r"edge_index_dict has relations "
        r"\[\('lane', 'succesor_1', 'lane'\)\] that this "
        r"layer has no weights for",
    ):
        fast_hmp(layer, data.x_dict, ei, data.edge_attr_dict)
    with pytest.raises(ValueError, match="edge_term_dict has relations"):
        fast_hmp(layer, data.x_dict, data.edge_index_dict, data.edge_attr_dict, edge_term_dict={typo: torch.zeros(1)})
    with pytest.raises(ValueError, match="edge_attr_dict has relations"):
        edge_terms(layer, {typo: torch.zeros(14, 4)})


def test_fused_message_max_matches_concatenated_scatter_and_gradcheck():
    torch.manual_seed(0)
    kw = dict(dtype=torch.float64, requires_grad=True)
    src_a, src_b = torch.randn(6, 3, **kw), torch.randn(4, 3, **kw)
    edge_a, shared_b = torch.randn(10, 3, **kw), torch.randn(2, 3, **kw)
    ei_a, ei_b = get_random_edge_index(6, 7, 10), get_random_edge_index(4, 7, 9)
    ei_c = get_random_edge_index(4, 7, 5)
    share = torch.randint(0, 2, (9,))

    def fused(src_a, src_b, edge_a, shared_b):
        return fused_message_max(
            [
                RelationMessages(src_a, ei_a[0], ei_a[1], edge_a),
                RelationMessages(src_b, ei_b[0], ei_b[1], shared_b, share),
                RelationMessages(src_b, ei_c[0], ei_c[1]),
            ],
            8,
        )

    def reference(src_a, src_b, edge_a, shared_b):
        msgs = torch.cat([src_a[ei_a[0]] + edge_a, src_b[ei_b[0]] + shared_b[share], src_b[ei_c[0]]])
        dst = torch.cat([ei_a[1], ei_b[1], ei_c[1]])
        return scatter(msgs, dst, 0, 8, reduce="max")

    inputs = (src_a, src_b, edge_a, shared_b)
    out = fused(*inputs)
    assert torch.equal(out, reference(*inputs))
    assert torch.equal(out[7], torch.zeros(3, dtype=torch.float64))
    assert torch.autograd.gradcheck(fused, inputs)
    grads = torch.autograd.grad(fused(*inputs).sum(), inputs)
    expected = torch.autograd.grad(reference(*inputs).sum(), inputs)
    for g, e in zip(grads, expected):
        assert torch.allclose(g, e)


def test_fused_message_max_projects_sending_rows_on_the_fly():
    # source_weight: the sending rows are projected inside the message
    # buffer (inference) or as an ordinary table (autograd); both equal the
    # materialised messages.
    torch.manual_seed(0)
    kw = dict(dtype=torch.float64, requires_grad=True)
    rows, weight = torch.randn(6, 4, **kw), torch.randn(3, 4, **kw)
    edge, shared = torch.randn(5, 3, **kw), torch.randn(2, 3, **kw)
    src_b = torch.randn(4, 3, **kw)
    ei_a, ei_b = get_random_edge_index(6, 7, 5), get_random_edge_index(6, 7, 4)
    ei_c = get_random_edge_index(4, 7, 6)
    share = torch.tensor([1, 0, 1, 1])

    def fused(rows, weight, edge, shared, src_b):
        return fused_message_max(
            [
                RelationMessages(rows, ei_a[0], ei_a[1], edge, source_weight=weight),
                RelationMessages(rows, ei_b[0], ei_b[1], shared, share, weight),
                RelationMessages(src_b, ei_c[0], ei_c[1]),
                RelationMessages(rows, ei_c[0], ei_c[1], source_weight=weight),
            ],
            8,
        )

    def reference(rows, weight, edge, shared, src_b):
        proj = rows @ weight.t()
        msgs = torch.cat([proj[ei_a[0]] + edge, proj[ei_b[0]] + shared[share], src_b[ei_c[0]], proj[ei_c[0]]])
        dst = torch.cat([ei_a[1], ei_b[1], ei_c[1], ei_c[1]])
        return scatter(msgs, dst, 0, 8, reduce="max")

    inputs = (rows, weight, edge, shared, src_b)
    expected = reference(*inputs)
    with torch.no_grad():
        torch.testing.assert_close(fused(*inputs), expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(fused(*inputs), expected, atol=1e-12, rtol=0)
    assert torch.autograd.gradcheck(fused, inputs)
    # under autocast the edge term comes out of F.linear in bfloat16 while the
    # rows stay float32: the on-the-fly projection follows autocast too
    rows32, weight32 = rows.detach().float(), weight.detach().float()
    attr = torch.randn(5, 4)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        edge16 = F.linear(attr, weight32)
        out = fused_message_max([RelationMessages(rows32, ei_a[0], ei_a[1], edge16, source_weight=weight32)], 8)
    expected = scatter((rows32 @ weight32.t())[ei_a[0]] + attr @ weight32.t(), ei_a[1], 0, 8, reduce="max")
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), expected, atol=0.1, rtol=0.02)


def test_inference_forward_equals_the_autograd_forward():
    # Without autograd, relations with fewer edges than source rows project
    # only their sending rows, straight into the message buffer.
    torch.manual_seed(0)
    data = make_scene(torch.float64)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4).double()
    for edge_type in EDGE_TYPES[:2]:  # fewer edges than source rows
        data[edge_type].edge_index = data[edge_type].edge_index[:, :4]
        data[edge_type].edge_attr = data[edge_type].edge_attr[:4]
    with torch.no_grad():
        fast = fast_hmp(layer, data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    slow = fast_hmp(layer, data.x_dict, data.edge_index_dict, data.edge_attr_dict)
    for t in slow:
        torch.testing.assert_close(fast[t], slow[t], atol=1e-12, rtol=0)


def test_update_folds_the_destination_projection_exactly():
    # The fused layer folds W_d into W_f when nodes outnumber the input
    # width; both branches are the paper's update.
    torch.manual_seed(0)
    update = HMPUpdate(6, 5).double()
    for num in (3, 40):  # below and above the input width
        aggr, x = torch.randn(num, 5).double(), torch.randn(num, 6).double()
        out = _update(update, aggr, x)
        expected = torch.stack([reference_update(update, aggr[j], x[j]) for j in range(num)])
        torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)


def test_x_index_dict_equals_gathered_copies_with_gradients():
    # Nodes given as copies of a few rows (GoRela's decoder map copies):
    # same outputs and gradients as the gathered features, in float64.
    torch.manual_seed(0)
    data = make_scene(torch.float64)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4).double()
    base = data["lane"].x[:5].clone().requires_grad_()
    index = torch.tensor([0, 1, 1, 2, 3, 4, 4, 4, 0, 2, 3, 1])  # 12 copies
    agent = data["agent"].x
    shared = fast_hmp(
        layer, {"lane": base, "agent": agent}, data.edge_index_dict, data.edge_attr_dict, x_index_dict={"lane": index}
    )
    loss = sum((v * v.detach().sin()).sum() for v in shared.values())
    grads = torch.autograd.grad(loss, [base, *layer.parameters()], allow_unused=True)
    gathered = fast_hmp(layer, {"lane": base[index], "agent": agent}, data.edge_index_dict, data.edge_attr_dict)
    for t in shared:
        torch.testing.assert_close(shared[t], gathered[t], atol=1e-12, rtol=0)
    loss = sum((v * v.detach().sin()).sum() for v in gathered.values())
    expected = torch.autograd.grad(loss, [base, *layer.parameters()], allow_unused=True)
    for g, e in zip(grads, expected):
        if e is None:
            assert g is None
        else:
            torch.testing.assert_close(g, e, atol=1e-10, rtol=0)
    with pytest.raises(IndexError, match=r"x_index_dict\['lane'\]"):
        fast_hmp(
            layer,
            {"lane": base, "agent": agent},
            data.edge_index_dict,
            data.edge_attr_dict,
            x_index_dict={"lane": index + 1},
        )
    with pytest.raises(ValueError, match="x_dict lacks"):
        fast_hmp(
            layer,
            {"lane": base, "agent": agent},
            data.edge_index_dict,
            data.edge_attr_dict,
            x_index_dict={"road": index},
        )


@pytest.mark.parametrize("grad", [False, True])
def test_row_edges_equal_the_copies_edges(grad):
    # Full copies of 5 lane rows for 3 agents (GoRela's faithful decoder):
    # the lane-lane relations given among the rows (row_edge_index_dict)
    # give the layer of the copies' own edges, outputs and gradients.
    torch.manual_seed(0)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4).double()
    rows, groups = torch.randn(5, 8).double(), 3
    agent = torch.randn(groups, 6).double()
    index = torch.arange(5).repeat(groups)
    owner = torch.arange(groups).repeat_interleave(5)
    # row 4 receives no lane-lane edge; copies 0-3 no agent message
    row_edges = {
        EDGE_TYPES[0]: torch.tensor([[0, 1, 2, 3, 1], [1, 2, 3, 0, 0]]),
        EDGE_TYPES[1]: torch.tensor([[4, 2], [3, 1]]),
    }
    attrs = {e: torch.randn(v.size(1), 4).double() for e, v in row_edges.items()}
    copies = torch.arange(groups * 5)
    agent_edges = {
        EDGE_TYPES[2]: torch.stack([owner[4:], copies[4:]]),
        EDGE_TYPES[3]: torch.stack([copies, owner]),
        EDGE_TYPES[4]: torch.tensor([[0, 1, 2], [1, 2, 0]]),
    }
    copy_edges, attr_index = dict(agent_edges), {}
    for e, v in row_edges.items():
        shift = (5 * torch.arange(groups)).repeat_interleave(v.size(1))
        copy_edges[e] = v.repeat(1, groups) + shift
        attr_index[e] = torch.arange(v.size(1)).repeat(groups)
    attrs.update({e: torch.randn(v.size(1), 4).double() for e, v in agent_edges.items()})
    params = [p for p in layer.parameters()]

    def run(row_edge_index_dict, edge_index_dict):
        base = rows.clone().requires_grad_()
        with torch.set_grad_enabled(grad):
            out = fast_hmp(
                layer,
                {"lane": base, "agent": agent},
                edge_index_dict,
                attrs,
                attr_index,
                x_index_dict={"lane": index},
                row_edge_index_dict=row_edge_index_dict,
            )
        if not grad:
            return out, []
        loss = sum((v * v.detach().sin()).sum() for v in out.values())
        return out, torch.autograd.grad(loss, [base, *params], allow_unused=True)

    shared, shared_grads = run(row_edges, agent_edges)
    copied, copied_grads = run(None, copy_edges)
    for t in copied:
        torch.testing.assert_close(shared[t], copied[t], atol=1e-12, rtol=0)
    for g, e in zip(shared_grads, copied_grads):
        assert (g is None) == (e is None)
        if e is not None:
            torch.testing.assert_close(g, e, atol=1e-10, rtol=0)
    with pytest.raises(ValueError, match="not a relation of this layer between node types of x_index_dict"):
        fast_hmp(
            layer,
            {"lane": rows, "agent": agent},
            agent_edges,
            attrs,
            x_index_dict={"lane": index},
            row_edge_index_dict={EDGE_TYPES[4]: agent_edges[EDGE_TYPES[4]]},
        )
    with pytest.raises(
        IndexError,
        match=r"row_edge_index_dict\[\('lane', "
        r"'succ', 'lane'\)\] target index 5 is out of range",
    ):
        fast_hmp(
            layer,
            {"lane": rows, "agent": agent},
            agent_edges,
            attrs,
            x_index_dict={"lane": index},
            row_edge_index_dict={EDGE_TYPES[0]: torch.tensor([[0], [5]])},
        )


@pytest.mark.parametrize("grad", [False, True])
def test_precomputed_edge_terms_equal_edge_attributes(grad):
    # A fixed geometry's edge terms (W_e e + b), computed once and passed as
    # edge_term_dict, give the same layer, per edge or shared
    # (edge_attr_index), with and without autograd.
    torch.manual_seed(0)
    data = make_scene(torch.float64)
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4).double()
    shared = EDGE_TYPES[0]
    attr_index = {shared: torch.randint(0, 3, (14,))}
    edge_attr = dict(data.edge_attr_dict)
    edge_attr[shared] = edge_attr[shared][:3]
    data[EDGE_TYPES[1]].edge_index = data[EDGE_TYPES[1]].edge_index[:, :4]
    edge_attr[EDGE_TYPES[1]] = edge_attr[EDGE_TYPES[1]][:4]  # fast path
    fixed = EDGE_TYPES[:3]
    terms = edge_terms(layer, {e: edge_attr[e] for e in fixed})
    assert sorted(terms) == sorted(fixed)
    assert terms[shared].shape == (3, 7)
    rest = {e: v for e, v in edge_attr.items() if e not in fixed}
    with torch.set_grad_enabled(grad):
        expected = fast_hmp(layer, data.x_dict, data.edge_index_dict, edge_attr, attr_index)
        out = fast_hmp(layer, data.x_dict, data.edge_index_dict, rest, attr_index, edge_term_dict=terms)
    for t in expected:
        torch.testing.assert_close(out[t], expected[t], atol=1e-12, rtol=0)


def test_edge_term_errors():
    data = make_scene()
    layer = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES, edge_dim=4)
    rel = EDGE_TYPES[0]
    terms = edge_terms(layer, {rel: data[rel].edge_attr})
    rest = {e: v for e, v in data.edge_attr_dict.items() if e != rel}
    with pytest.raises(ValueError, match="has both an edge_attr_dict and an edge_term_dict entry"):
        fast_hmp(layer, data.x_dict, data.edge_index_dict, data.edge_attr_dict, edge_term_dict=terms)
    with pytest.raises(
        ValueError,
        match=r"edge_term_dict\[\('lane', 'succ', "
        r"'lane'\)\] must have shape \[E, 7\]",
    ):
        fast_hmp(layer, data.x_dict, data.edge_index_dict, rest, edge_term_dict={rel: data[rel].edge_attr})
    with pytest.raises(ValueError, match="has 13 rows but there are 14"):
        fast_hmp(layer, data.x_dict, data.edge_index_dict, rest, edge_term_dict={rel: terms[rel][:-1]})
    plain = HeteroHMP({"lane": 8, "agent": 6}, 7, EDGE_TYPES)
    assert edge_terms(plain, data.edge_attr_dict) == {}
    with pytest.raises(ValueError, match="relation has no edge attributes"):
        fast_hmp(plain, data.x_dict, data.edge_index_dict, edge_term_dict=terms)
