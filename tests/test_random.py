import torch

from auv_torchrl.random import BatchedStreams, run_seed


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
