import torch

from auv_torchrl.random import _ROWS, BatchedStreams, run_seed


def test_element_stream_independent_of_batch_size_and_of_other_elements():
    alone = BatchedStreams((1,), seed=7, first=3, block=16)
    among = BatchedStreams((10,), seed=7, block=16)
    mask = torch.zeros(10, dtype=torch.bool)
    draws_alone, draws_among = [], []
    for _step in range(40):  # crosses several refills
        draws_alone.append(alone.normal(3)[0])
        # the other elements draw at random times: element 3 must not notice
        mask = torch.rand(10) < 0.5
        mask[3] = True
        draws_among.append(among.normal(3, mask=mask)[3])
    assert torch.equal(torch.stack(draws_alone), torch.stack(draws_among))


def test_masked_elements_get_zero_and_shapes():
    s = BatchedStreams((2, 3), seed=1)
    mask = torch.tensor([[True, False, True], [False, False, True]])
    u = s.uniform(4, mask=mask)
    assert u.shape == (2, 3, 4)
    assert (u[~mask] == 0).all() and ((u[mask] > 0) & (u[mask] < 1)).all()


def test_normal_moments_and_state_roundtrip():
    s = BatchedStreams((4,), seed=3, block=1000)
    z = torch.cat([s.normal(100) for _ in range(50)], dim=-1)
    assert z.mean().abs() < 0.05 and (z.std() - 1).abs() < 0.05
    state = s.state_dict()
    a = s.uniform(5)
    s.load_state_dict(state)
    assert torch.equal(a, s.uniform(5))
    assert run_seed(7, 0) != run_seed(7, 1)


def test_masked_normal_gives_zeros_to_undrawn_elements_and_the_unmasked_numbers_to_drawn_ones():
    # the drawn elements get the inverse CDF of their own uniforms; the others exactly 0 (not NaN)
    s, twin = BatchedStreams((6,), seed=4, block=8), BatchedStreams((6,), seed=4, block=8)
    mask = torch.tensor([True, False, False, True, True, False])
    for _ in range(5):  # crosses refills
        z = s.normal(3, mask=mask)
        u = twin.uniform(3, mask=mask)
        assert torch.equal(z[~mask], torch.zeros(3, 3))
        assert torch.equal(z[mask], torch.special.ndtri(u[mask].double()).float())


def test_unmasked_draws_equal_masked_draws_of_all_elements():
    a, b = BatchedStreams((2, 3), seed=8, block=10), BatchedStreams((2, 3), seed=8, block=10)
    for k in (4, 0, 3, 4, 1, 4):
        assert torch.equal(a.uniform(k), b.uniform(k, mask=torch.ones(2, 3, dtype=torch.bool)))


def test_uniform_at_rows_equals_the_masked_draw():
    a, b = BatchedStreams((2, 4), seed=2, block=6), BatchedStreams((2, 4), seed=2, block=6)
    g = torch.Generator().manual_seed(1)
    for k in (3, 1, 4, 0, 3, 3):  # crosses refills
        mask = torch.rand(2, 4, generator=g) < 0.6
        rows = mask.reshape(-1).nonzero().squeeze(-1)
        got = b.uniform_at(rows, k)
        assert got.shape == (rows.numel(), k)
        assert torch.equal(got, a.uniform(k, mask=mask).reshape(8, k)[rows])
    assert torch.equal(a.uniform(2), b.uniform(2))  # both streams advanced alike


def _generator_draws(seed: int, element: int, total: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(run_seed(seed, element))
    return torch.rand(total, generator=g, dtype=torch.float64).clamp_(1e-12, 1 - 1e-12)


def test_each_element_reads_its_own_generator_in_order_on_the_aligned_and_the_gather_paths():
    # the independent truth: element i's draws, concatenated, are torch.rand from a generator seeded with
    # run_seed(seed, i), whichever path (aligned slice, gather after a masked draw, refills) served them
    s = BatchedStreams((2, 3), seed=5, block=8)
    sizes = (3, 5, 0, 8, 1, 2, 7, 4)
    got = [s.uniform(k).reshape(6, k) for k in sizes]
    event = s.uniform(2, 4)
    assert event[..., 1, 3].is_contiguous()  # the aligned path's event-major layout
    got.append(event.reshape(6, 8))
    mask = torch.tensor([[True, False, True], [False, True, False]])
    masked = s.uniform(3, mask=mask).reshape(6, 3)  # the elements now sit at different positions
    tail = [s.uniform(k).reshape(6, k) for k in (2, 6, 5)]
    for i in range(6):
        row = [g[i] for g in got] + ([masked[i]] if mask.reshape(-1)[i] else []) + [t[i] for t in tail]
        draws = torch.cat(row)
        assert torch.equal(draws, _generator_draws(5, i, draws.numel()).float())


def test_float64_draws_equal_the_generator_and_a_reload_keeps_the_aligned_path():
    s = BatchedStreams((4,), seed=9, block=6, dtype=torch.float64)
    first = torch.cat([s.uniform(4), s.uniform(4)], -1)
    state = s.state_dict()
    again = BatchedStreams((4,), seed=0, block=6, dtype=torch.float64)
    again.load_state_dict(state)
    rest, rest_again = s.uniform(5), again.uniform(5)
    assert torch.equal(rest, rest_again)
    for i in range(4):
        assert torch.equal(torch.cat([first[i], rest[i]]), _generator_draws(9, i, 13))
    out = s.uniform(3)
    kept = out.clone()
    for _ in range(4):  # refills overwrite the block: the draws returned before must not change
        s.uniform(5)
    assert torch.equal(out, kept)


def test_unmasked_draws_from_aligned_streams_read_no_tensor_on_the_host():
    # the batched runner's path: from the seed on every element is at the same position, so neither the read
    # nor the refill check may call .item()/int()/bool() on a tensor (aten._local_scalar_dense)
    from torch.utils._python_dispatch import TorchDispatchMode

    class CountSyncs(TorchDispatchMode):
        syncs = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func is torch.ops.aten._local_scalar_dense.default:
                CountSyncs.syncs += 1
            return func(*args, **(kwargs or {}))

    s = BatchedStreams((3, 4), seed=1, block=16)
    with CountSyncs():
        for k in (5, 5, 5, 16, 3):  # crosses refills
            s.uniform(k)
    assert CountSyncs.syncs == 0
    s.uniform(2, mask=torch.ones(3, 4, dtype=torch.bool))
    with CountSyncs():
        s.uniform(2)  # after a masked draw the general path runs, with its refill check on the host
    assert CountSyncs.syncs > 0


def test_aligned_draws_of_a_batch_wider_than_one_copy_tile_equal_each_elements_generator():
    # the aligned path copies its event-major output in tiles of _ROWS elements: 2.5 tiles here, the last one partial
    n = 2 * _ROWS + _ROWS // 2
    s = BatchedStreams((n,), seed=3, block=16)
    draws = torch.cat([s.uniform(5, 2).reshape(n, 10), s.uniform(7).reshape(n, 7)], -1)  # the second refills
    assert s.uniform(2, 3)[..., 0, 0].is_contiguous()
    for i in (0, _ROWS - 1, _ROWS, 2 * _ROWS + 1, n - 1):
        assert torch.equal(draws[i], _generator_draws(3, i, 17).float())


def _noisy_step(streams, x):
    # a step that draws twice (normal noise, then a uniform gate) and mixes the draws into the state
    z = streams.normal(2)
    u = streams.uniform(1)
    return torch.where(u < 0.5, x + z, x - z)


def test_a_fullgraph_compiled_draw_equals_eager_across_a_refill_without_recompiling():
    import torch._dynamo.config as dynamo_config

    # 3 draws per step from blocks of 16: a refill every 5 steps, each refill inside the compiled graph's op
    steps, eager, compiled = 12, BatchedStreams((4,), seed=9, block=16), BatchedStreams((4,), seed=9, block=16)
    x_e = x_c = torch.zeros(4, 2)
    torch._dynamo.reset()
    step = torch.compile(_noisy_step, fullgraph=True)
    outs_e, outs_c = [], []
    with dynamo_config.patch(error_on_recompile=True):
        for _ in range(steps):
            x_e, x_c = _noisy_step(eager, x_e), step(compiled, x_c)
            outs_e.append(x_e)
            outs_c.append(x_c)
    # the same draws in program order (a reordered or merged draw would differ by O(1), not by rounding)
    torch.testing.assert_close(torch.stack(outs_c), torch.stack(outs_e), rtol=1e-6, atol=1e-6)
    assert torch.equal(compiled._pos, eager._pos) and torch.equal(compiled._buf, eager._buf)
    # both still draw the generators' numbers afterwards, in step
    assert torch.equal(compiled.uniform(3), eager.uniform(3))


def test_a_copy_of_the_streams_draws_from_its_own_state_in_a_compiled_graph():
    import copy
    import pickle

    s = BatchedStreams((3,), seed=2, block=8)
    s.uniform(2)
    before = s.state_dict()
    for twin in (copy.deepcopy(s), pickle.loads(pickle.dumps(s))):
        torch._dynamo.reset()
        torch.compile(lambda t: t.uniform(3) + 0, fullgraph=True)(twin)
        assert torch.equal(s._pos, before["pos"]) and torch.equal(s._buf, before["buf"])  # the original untouched
        assert twin._pos.tolist() == [5] * 3
