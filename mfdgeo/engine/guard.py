"""The non-finite guard of a run: a NaN or inf in the loss, an update, a
parameter, a buffer, Adam's state or the bins' range stops the run before
anything is saved (:class:`~mfdgeo.engine.checkpoint.NonFiniteError`), or,
with ``--non_finite skip``, undoes the step (from a snapshot taken before its
forward pass) and counts it."""

from __future__ import annotations

import copy
import math

import torch
import torch.distributed as dist

from mfdgeo.engine.checkpoint import NonFiniteError
from mfdgeo.engine.networks import Networks


class NonFiniteGuard:
    """Watches ``nets`` and ``optimizer`` (their bins: ``nets.bins``) on a run
    of ``world`` ranks; ``skip``: --non_finite skip. ``last_good()`` names the
    last good checkpoint for the messages."""

    def __init__(self, nets: Networks, optimizer, world: int, device, skip: bool, last_good):
        self.nets, self.optimizer, self.world, self.device = nets, optimizer, world, device
        self.skip, self.last_good = skip, last_good
        self.skipped_steps = 0  # --non_finite skip: steps whose update was undone

    def all_ranks(self, ok: bool) -> bool:
        """``ok`` on every rank (one rank's NaN must not leave the others
        waiting in the gradients' all-reduce)."""
        if self.world == 1:
            return ok
        flag = torch.tensor([1.0 if ok else 0.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MIN)
        return bool(flag.item())

    def _bounds(self) -> tuple[float, float]:
        return (self.nets.bins.min_depth_bin, self.nets.bins.max_depth_bin)

    def _state_tensors(self) -> list:
        """The floating tensors :meth:`first_non_finite` searches."""
        nets = self.nets.modules().values()
        tensors = [t for net in nets for t in [*net.parameters(), *net.buffers()]]
        tensors += [v for state in self.optimizer.state.values() for v in state.values()]
        return [t for t in tensors if torch.is_tensor(t) and t.is_floating_point() and t.numel()]

    def finite(self) -> bool:
        """Every parameter, buffer and optimiser state finite (one
        synchronisation when they are)."""
        return _all_finite(self._state_tensors()) and all(map(math.isfinite, self._bounds()))

    def first_non_finite(self) -> str | None:
        """The first parameter, buffer, optimiser state or depth-range bound
        that is not finite, by name; None when all are."""
        # Checked at once first: the search's one synchronisation per tensor
        # (thousands) is for a failure.
        if self.finite():
            return None
        names = {}
        for net_name, net in self.nets.modules().items():
            for name, tensor in [*net.named_parameters(), *net.named_buffers()]:
                names[id(tensor)] = f"{net_name}.{name}"
                if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                    return f"parameter {net_name}.{name}"
        for param, state in self.optimizer.state.items():
            for key, value in state.items():
                if torch.is_tensor(value) and value.is_floating_point():
                    if not bool(torch.isfinite(value).all()):
                        return f"Adam's {key} of {names.get(id(param), 'a parameter')}"
        bounds = self._bounds()
        if not all(math.isfinite(b) for b in bounds):
            return f"the depth range {bounds}"
        return None

    def require_finite(self, step: int) -> None:
        """NonFiniteError naming the step and the first non-finite tensor: a
        save never writes a broken model over a good one."""
        bad = self.first_non_finite()
        if bad is not None:
            raise NonFiniteError(
                f"step {step}: {bad} is not finite; nothing saved, the last good "
                f"checkpoint stays ({self.last_good()})"
            )

    def snapshot(self) -> dict | None:
        """The state a skipped step returns to (None without --non_finite skip)."""
        if not self.skip:
            return None
        return {
            "models": {
                n: copy.deepcopy(net.state_dict()) for n, net in self.nets.modules().items()
            },
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "depth_range": self.nets.bins.state_dict(),
        }

    def _restore(self, snapshot: dict) -> None:
        for name, net in self.nets.modules().items():
            net.load_state_dict(snapshot["models"][name])
        self.optimizer.load_state_dict(snapshot["optimizer"])
        self.nets.bins.load_state_dict(snapshot["depth_range"])

    def non_finite(self, step: int, what: str, terms: dict, snapshot: dict | None = None) -> dict:
        """Step ``step`` went non-finite (``what``): NonFiniteError, or with
        --non_finite skip the state of ``snapshot`` back and the step counted."""
        if snapshot is not None:
            self._restore(snapshot)
        if not self.skip:
            raise NonFiniteError(
                f"step {step}: {what}; nothing saved, the last good checkpoint "
                f"stays ({self.last_good()}); --non_finite skip goes on without the step"
            )
        self.skipped_steps += 1
        self.optimizer.zero_grad(set_to_none=True)
        return {**terms, "skipped_steps": self.skipped_steps}


def _all_finite(tensors: list) -> bool:
    """Whether every element of ``tensors`` is finite. One float64 sum per
    tensor first (NaN and inf survive a sum, and a float64 sum of float32 or
    narrower values cannot overflow): 4-5x faster on a CPU than an inf-norm
    or an isfinite per tensor. Only when a sum is not finite (a non-finite
    element, or float64 values near their limit) is each element checked."""
    if not tensors:
        return True
    sums = torch.stack([t.sum(dtype=torch.float64) for t in tensors])
    if bool(sums.isfinite().all()):
        return True
    return all(bool(torch.isfinite(t).all()) for t in tensors)
