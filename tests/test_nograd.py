"""`nograd.no_grad`: gradients off inside, the caller's mode restored after, errors pass through."""

import pytest
import torch

from avtd_dist.nograd import no_grad


@no_grad
def _square(x: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """Doc."""
    return x * x, torch.is_grad_enabled()


def test_no_grad_turns_gradients_off_and_restores_the_mode() -> None:
    x = torch.ones(3, requires_grad=True)
    y, inside = _square(x)
    assert not inside and not y.requires_grad
    assert torch.is_grad_enabled()  # The caller's mode is back.
    with torch.no_grad():
        _, inside = _square(x)
        assert not inside and not torch.is_grad_enabled()
    assert _square.__doc__ == "Doc." and _square.__name__ == "_square"


def test_no_grad_restores_the_mode_after_an_error() -> None:
    @no_grad
    def fail() -> None:
        raise ValueError("boom")

    with pytest.raises(ValueError, match="boom"):
        fail()
    assert torch.is_grad_enabled()
