"""The argument checks every op relies on: each error names the argument and what is allowed."""

import pytest
import torch

from warpnerf._checks import check_float, check_int, check_same_device, check_tensor


def test_check_tensor_accepts_a_matching_tensor():
    x = torch.zeros(4, 3)
    assert check_tensor("x", x, shape=(None, 3), dtypes=(torch.float32,), finite=True) is x


@pytest.mark.parametrize(
    "value, kwargs, error, words",
    [
        ([1.0], {}, TypeError, ["x must be a torch.Tensor", "list"]),
        (
            torch.zeros(4, 3, dtype=torch.int32),
            {"dtypes": (torch.float32,)},
            TypeError,
            ["x must have dtype float32", "got int32"],
        ),
        (
            torch.zeros(4, 2),
            {"shape": (None, 3)},
            ValueError,
            ["x must have shape [*, 3]", "[4, 2]"],
        ),
        (torch.zeros(4), {"shape": (None, 3)}, ValueError, ["x must have shape [*, 3]"]),
        (torch.tensor([0.0, float("nan")]), {"finite": True}, ValueError, ["x must be finite"]),
        (torch.tensor([float("inf")]), {"finite": True}, ValueError, ["x must be finite"]),
        (torch.zeros(1), {"device": "meta"}, ValueError, ["x must be on device meta"]),
    ],
)
def test_check_tensor_rejects(value, kwargs, error, words):
    with pytest.raises(error) as info:
        check_tensor("x", value, **kwargs)
    for word in words:
        assert word in str(info.value)


def test_check_same_device_names_the_odd_one_out():
    a = torch.zeros(1)
    assert check_same_device(a=a, b=torch.zeros(2)) == a.device
    with pytest.raises(ValueError, match="b is on meta but a is on cpu"):
        check_same_device(a=a, b=torch.zeros(1, device="meta"))


def test_check_int_and_float_ranges():
    assert check_int("n", 3, low=1, high=5) == 3
    with pytest.raises(ValueError, match=r"n must be in \[1, 5\], got 0"):
        check_int("n", 0, low=1, high=5)
    with pytest.raises(TypeError, match="n must be an int"):
        check_int("n", 2.0)
    with pytest.raises(TypeError, match="n must be an int"):
        check_int("n", True)
    assert check_float("s", 2, positive=True) == 2.0
    with pytest.raises(ValueError, match="s must be > 0, got 0.0"):
        check_float("s", 0.0, positive=True)
    with pytest.raises(ValueError, match="s must be finite"):
        check_float("s", float("nan"))
    with pytest.raises(ValueError, match=r"s must be in \[0, 1\], got 1.5"):
        check_float("s", 1.5, low=0, high=1)
