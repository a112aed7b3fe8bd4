"""check_finite: a NaN or an infinity anywhere raises naming its tensor; finite values never raise."""

import pytest
import torch

from auv_torchrl.checks import check_finite


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64, torch.complex64])
def test_names_the_tensor_holding_a_non_finite_entry(bad, dtype):
    good = torch.ones(5, 3, dtype=dtype)
    worse = torch.ones(5, 3, dtype=dtype)
    worse[3, 1] = bad
    with pytest.raises(ValueError, match="^second: contains NaN or inf$"):
        check_finite(first=good, second=worse, third=good)


def test_infinities_of_both_signs_and_the_first_bad_tensor_is_named():
    # +inf and -inf cancel into a NaN sum: still caught; with two bad tensors the first is named
    x = torch.tensor([float("inf"), -float("inf"), 1.0])
    with pytest.raises(ValueError, match="^a: contains"):
        check_finite(a=x, b=torch.tensor([float("nan")]))
    with pytest.raises(ValueError, match="^b: contains"):
        check_finite(a=torch.zeros(3), b=torch.tensor([float("inf")], dtype=torch.float64))


def test_finite_values_whose_sum_overflows_pass():
    # every entry is finite although the sum overflows (float16 max is 65504, float32 max ~3.4e38)
    check_finite(h=torch.full((4,), 6.0e4, dtype=torch.float16), f=torch.full((3,), 3.0e38))
    check_finite(f=torch.tensor([3.0e38, 3.0e38, -1.0]), g=torch.tensor([-3.0e38]))


def test_integer_bool_empty_and_grad_tensors():
    check_finite(i=torch.tensor([2**62, 2**62]), b=torch.ones(3, dtype=torch.bool), e=torch.zeros(0, 4))
    check_finite()
    w = torch.randn(4, requires_grad=True)
    check_finite(w=w)
    assert w.grad is None and not w.isnan().any()
    w2 = (w * float("nan")).detach().requires_grad_()
    with pytest.raises(ValueError, match="^w2: contains"):
        check_finite(w2=w2)
