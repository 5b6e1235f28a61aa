"""The hand-written TAG layer against PyTorch Geometric's TAGConv (test-only oracle)."""

import pytest
import torch

from graphite_features.graph import normalized_adjacency
from graphite_features.nn import TAGConv

tg = pytest.importorskip("torch_geometric")


def directed_graph(num_nodes=12, num_edges=40, seed=0, dtype=torch.float64):
    """Random directed weighted graph with a duplicate edge, a self-loop and a node with no in-edges."""
    g = torch.Generator().manual_seed(seed)
    src = torch.randint(0, num_nodes, (num_edges,), generator=g)
    dst = torch.randint(0, num_nodes - 1, (num_edges,), generator=g)  # node N-1 receives nothing
    src = torch.cat([src, src[:1], torch.tensor([3])])
    dst = torch.cat([dst, dst[:1], torch.tensor([3])])
    w = torch.rand(len(src), generator=g, dtype=dtype) + 0.1
    return torch.stack([src, dst]), w


@pytest.mark.parametrize("K", [1, 2, 3])
@pytest.mark.parametrize("f_in,f_out", [(6, 8), (32, 16), (8, 1)])  # widening and Horner paths
def test_matches_pyg_float64(K, f_in, f_out):
    ei, w = directed_graph()
    x = torch.randn(12, f_in, dtype=torch.float64, generator=torch.Generator().manual_seed(K))
    ref = tg.nn.TAGConv(f_in, f_out, K=K).double()
    torch.nn.init.normal_(ref.bias)  # a non-zero bias must also agree
    ours = TAGConv(f_in, f_out, K=K).double()
    ours.load_state_dict(ref.state_dict(), strict=True)
    torch.testing.assert_close(ours(x, normalized_adjacency(ei, w, 12)), ref(x, ei, w), atol=1e-10, rtol=0)


@pytest.mark.parametrize("K", [1, 2, 3])
def test_matches_pyg_float32_random_weighted_graphs(K):
    for seed in range(3):
        ei, w = directed_graph(num_nodes=50, num_edges=300, seed=seed, dtype=torch.float32)
        x = torch.randn(50, 16, generator=torch.Generator().manual_seed(seed))
        ref = tg.nn.TAGConv(16, 32, K=K)
        ours = TAGConv(16, 32, K=K)
        ours.load_state_dict(ref.state_dict(), strict=True)
        torch.testing.assert_close(ours(x, normalized_adjacency(ei, w, 50)), ref(x, ei, w), atol=1e-5, rtol=0)


def test_out_degree_normalisation_would_not_match():
    """The oracle can fail: normalising by out-degree on a directed graph gives another answer."""
    ei, w = directed_graph()
    x = torch.randn(12, 6, dtype=torch.float64)
    ref = tg.nn.TAGConv(6, 8, K=2).double()
    ours = TAGConv(6, 8, K=2).double()
    ours.load_state_dict(ref.state_dict())
    out_deg = torch.zeros(12, dtype=torch.float64).index_add_(0, ei[0], w)
    inv = out_deg.pow(-0.5).nan_to_num(posinf=0.0)
    wrong = torch.sparse_coo_tensor(ei.flip(0), inv[ei[0]] * w * inv[ei[1]], (12, 12)).coalesce().to_sparse_csr()
    assert not torch.allclose(ours(x, wrong), ref(x, ei, w), atol=1e-6)


def test_parameter_names_follow_pyg():
    names = set(TAGConv(4, 5, K=3).state_dict())
    assert names == {"lins.0.weight", "lins.1.weight", "lins.2.weight", "lins.3.weight", "bias"}


def test_isolated_nodes_get_only_the_zero_hop_term():
    ei = torch.tensor([[0, 1], [1, 0]])
    w = torch.ones(2, dtype=torch.float64)
    conv = TAGConv(3, 2, K=2).double()
    x = torch.randn(3, 3, dtype=torch.float64)
    out = conv(x, normalized_adjacency(ei, w, 3))
    torch.testing.assert_close(out[2], x[2] @ conv.lins[0].weight.T + conv.bias)


@pytest.mark.parametrize("f_in,f_out", [(6, 16), (32, 16)])  # widening and Horner paths
def test_matches_pyg_under_inference_mode(f_in, f_out):
    """The extractor runs the layer under ``torch.inference_mode``; it must still give PyG's answer."""
    ei, w = directed_graph(num_nodes=50, num_edges=300, seed=4, dtype=torch.float32)
    ref = tg.nn.TAGConv(f_in, f_out, K=3)
    torch.nn.init.normal_(ref.bias)
    ours = TAGConv(f_in, f_out, K=3)
    ours.load_state_dict(ref.state_dict(), strict=True)
    x = torch.randn(50, f_in, generator=torch.Generator().manual_seed(5))
    expected = ref(x, ei, w).detach()
    with torch.inference_mode():
        out = ours(x, normalized_adjacency(ei, w, 50))
    assert not out.requires_grad
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)
