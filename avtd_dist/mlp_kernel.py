"""The ensemble MLPs' forward pass and its hand-written backward.

Used for the critics (with their regularizers) and the actor (plain ReLU layers). Autograd over
the critic's layer-by-layer code records a node per operation and, where members of
a fused group use different regularizers, splits every activation into runs and joins them again
with a copy. Here a layer computes x·W for all members with one batched matmul and then works
in place on contiguous member slices: the bias, the dropout mask, LayerNorm and its per-member
affine, ReLU; the backward pass is written out in the same slices. On the CPU that row work runs in
the C kernel of `native` (a pass per row); elsewhere, or without it, as torch operations (with
the bias in the matmul, `baddbmm`). The arithmetic is the layer-by-layer code's
(`EnsembleCritic.features` is the reference the tests hold it to).

`forward` returns a `Tape` and `backward` takes it: the SAC update chains them by hand (its
losses' gradients are closed-form), with no autograd graph at all. `MLPStack` wraps the pair as
one autograd node for everything else that differentiates through the networks.

LayerNorm's backward uses torch's fused kernel on the saved normalized activation n̂ with mean 0
and inverse deviation 1, which gives d/dn̂, then scales by the saved 1/σ: the same gradient as on
the pre-normalization input, without keeping that input.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from avtd_dist import native

LN_EPS = 1e-5  # torch.nn.functional.layer_norm's default, as in the reference.
FN_EPS = 1e-6  # The feature-norm floor of EnsembleCritic.


@dataclass(frozen=True)
class Run:
    """Members [start, stop) that share their regularizers."""

    start: int
    stop: int
    layer_norm: bool
    dropout: bool
    feature_norm: bool


@dataclass(frozen=True)
class Plan:
    """The static shape of a critic stack: its runs, hidden layer count and what has parameters."""

    runs: tuple[Run, ...]
    layers: int
    has_ln: bool  # LayerNorm parameters exist (some member uses LN).
    members: int

    def cut(self, t: torch.Tensor) -> list[torch.Tensor]:
        """t's member slices, one per run (views; t itself for a single run)."""
        if len(self.runs) == 1:
            return [t]
        return [t[r.start : r.stop] for r in self.runs]


@functools.cache
def _identity_affine_of(width: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.ones(width, dtype=dtype, device=device), torch.zeros(width, dtype=dtype, device=device)


def _identity_affine(like: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """A LayerNorm scale of ones and bias of zeros for `like`'s rows: given them, torch's CPU kernel
    normalizes in about half the time it takes without (the same n̂; the per-member affine follows).
    Under torch.compile, None: the compiler writes its own kernel."""
    if torch.compiler.is_compiling():
        return None, None
    return _identity_affine_of(like.shape[-1], like.dtype, like.device)


def _ln_rows(like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean 0 and inverse deviation 1, shaped as native_layer_norm's statistics for `like`."""
    shape = (*like.shape[:-1], 1)
    return like.new_zeros(shape), like.new_ones(shape)


NARROW = 8  # Products with at most this many output columns are computed transposed (`_narrow`).


def _narrow(x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """x [M, B, K] @ w [M, K, N] (+ bias [M, 1, N]) for a narrow N, as (wᵀ xᵀ)ᵀ: a [M, B, N] view.

    MKL's batched product with few output columns (the critic's Q head, N = 1; the actor's mean
    and log-std head; d/da) runs at a fraction of its rate; the transposed problem, N rows of
    output against the B-column activation, runs about 4x faster on the same numbers. With the C
    products on (`native.gemm_on`), the C kernel's `narrow` runs them instead (a contiguous result).
    """
    if native.narrow_usable(x, w, bias):  # The C kernel's narrow products (with the C products on).
        return native._narrow(x, w, bias)
    wt, xt = w.transpose(1, 2), x.transpose(1, 2)
    y = torch.bmm(wt, xt) if bias is None else torch.baddbmm(bias.transpose(1, 2), wt, xt)
    return y.transpose(1, 2)


def _mm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """a @ b batched over members (into `out`): the C product kernel where `native.gemm_usable`, else bmm."""
    if native.gemm_usable(a, b, out):
        return native._gemm(a, b, out)  # gemm_usable has checked what bmm would.
    return torch.bmm(a, b, out=out)


def _product(x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """x @ w (+ bias), batched over members: `_narrow` where w has at most NARROW columns."""
    if w.shape[-1] <= NARROW:
        return _narrow(x, w, bias)
    return torch.bmm(x, w) if bias is None else torch.baddbmm(bias, x, w)


@dataclass
class Tape:
    """What the backward pass of one `forward` needs: the layer inputs, the feature, the weights."""

    plan: Plan
    masks: Sequence[Sequence[torch.Tensor | None]]
    inputs: list[torch.Tensor]  # x, then each hidden layer's output but the last.
    feature: torch.Tensor  # The last hidden layer's output (FN applied).
    weights: Sequence[torch.Tensor]
    scales: Sequence[torch.Tensor]
    w_out: torch.Tensor
    normed: list[list[torch.Tensor | None]]
    rstds: list[list[torch.Tensor | None]]
    norms: list[torch.Tensor | None]

    def tensors(self) -> tuple[torch.Tensor, ...]:
        return (*self.inputs, self.feature, *self.weights, *self.scales, self.w_out)

    @staticmethod
    def from_saved(plan: Plan, masks: Sequence[Sequence[torch.Tensor | None]], saved: Sequence[torch.Tensor],
                   normed: list[list[torch.Tensor | None]], rstds: list[list[torch.Tensor | None]],
                   norms: list[torch.Tensor | None]) -> Tape:
        """A tape from `tensors()`' order (autograd's checked copies) and the rest."""
        layers = plan.layers
        n_scales = layers if plan.has_ln else 0
        return Tape(plan, masks, list(saved[:layers]), saved[layers], saved[layers + 1 : 2 * layers + 1],
                    saved[2 * layers + 1 : 2 * layers + 1 + n_scales], saved[-1], normed, rstds, norms)


def forward(plan: Plan, masks: Sequence[Sequence[torch.Tensor | None]], x: torch.Tensor,
            params: Sequence[torch.Tensor]) -> tuple[torch.Tensor, Tape]:
    """The outputs [M, B, out] of every member from x [M, B, d], and the tape for `backward`.

    `params`: W_i and b_i of each hidden layer, then (if plan.has_ln) the LN scale and bias of each
    hidden layer, then the output layer's weight and bias. `masks[i][r]` is run r's
    inverted-dropout mask at layer i, or None. No autograd graph is recorded.
    """
    layers = plan.layers
    weights, biases = params[0 : 2 * layers : 2], params[1 : 2 * layers : 2]
    scales = params[2 * layers : 3 * layers] if plan.has_ln else ()
    shifts = params[3 * layers : 4 * layers] if plan.has_ln else ()
    w_out, b_out = params[-2], params[-1]
    inputs, normed, rstds = [], [], []
    h_in = x
    for i in range(layers):
        scale_parts = plan.cut(scales[i]) if plan.has_ln else None
        shift_parts = plan.cut(shifts[i]) if plan.has_ln else None
        affine = [*scale_parts, *shift_parts] if plan.has_ln else []  # type: ignore[misc]
        if native.usable(biases[i], *masks[i], *affine):
            # The bias add joins the C kernel's pass (baddbmm would first copy it into every row).
            bias_parts = plan.cut(biases[i])
            if native.gemm_usable(h_in, weights[i]):
                # Runs without LayerNorm take the bias, mask and ReLU in the product's store.
                fused = [(run.start, run.stop, native.GEMM_RELU, bias_parts[r], masks[i][r], None)
                         for r, run in enumerate(plan.runs) if not run.layer_norm] if native.fused_stores() else []
                h = native._gemm(h_in, weights[i], None, fused)
            else:
                fused = []
                h = torch.bmm(h_in, weights[i])
            layer_n, layer_r = _c_rows(plan, h, bias_parts, masks[i], scale_parts, shift_parts, bool(fused))
        else:
            h = torch.baddbmm(biases[i], h_in, weights[i])
            layer_n, layer_r = _torch_rows(plan, h, masks[i], scale_parts, shift_parts)
        inputs.append(h_in)
        normed.append(layer_n)
        rstds.append(layer_r)
        h_in = h
    norms: list[torch.Tensor | None] = []
    for run, part in zip(plan.runs, plan.cut(h_in)):
        if run.feature_norm:
            # f = y / max(‖y‖, ε), in place; f > 0 exactly where y > 0, so f serves ReLU's backward.
            norm = part.norm(dim=-1, keepdim=True)
            part.div_(norm.clamp_min(FN_EPS))
            norms.append(norm)
        else:
            norms.append(None)
    out = _product(h_in, w_out, b_out)
    return out, Tape(plan, masks, inputs, h_in, weights, scales, w_out, normed, rstds, norms)


Parts = Sequence[torch.Tensor] | None
Saved = tuple[list[torch.Tensor | None], list[torch.Tensor | None]]


def _c_rows(plan: Plan, h: torch.Tensor, bias_parts: Sequence[torch.Tensor], masks: Sequence[torch.Tensor | None],
            scale_parts: Parts, shift_parts: Parts, plain_done: bool = False) -> Saved:
    """A hidden layer's row work after its bias-free matmul, in the C kernel, run by run: the bias,
    the mask, LayerNorm and its affine where the run has it, ReLU. Returns n̂ and 1/σ per run.
    `plain_done`: the runs without LayerNorm had theirs in the product's store."""
    layer_n: list[torch.Tensor | None] = []
    layer_r: list[torch.Tensor | None] = []
    for r, (run, part) in enumerate(zip(plan.runs, plan.cut(h))):
        if run.layer_norm:
            n, rstd = native.ln_relu_forward(part, bias_parts[r], masks[r], scale_parts[r],  # type: ignore[index]
                                             shift_parts[r], LN_EPS)  # type: ignore[index]
            layer_n.append(n)
            layer_r.append(rstd)
        else:
            if not plain_done:
                native.bias_mask_relu(part, bias_parts[r], masks[r])
            layer_n.append(None)
            layer_r.append(None)
    return layer_n, layer_r


def _torch_rows(plan: Plan, h: torch.Tensor, masks: Sequence[torch.Tensor | None], scale_parts: Parts,
                shift_parts: Parts) -> Saved:
    """`_c_rows` in torch operations, on h with its bias already added."""
    layer_n: list[torch.Tensor | None] = []
    layer_r: list[torch.Tensor | None] = []
    for r, (run, part) in enumerate(zip(plan.runs, plan.cut(h))):
        mask = masks[r]
        if mask is not None:
            part.mul_(mask)
        if run.layer_norm:
            one, zero = _identity_affine(part)
            n, _, rstd = torch.native_layer_norm(part, part.shape[-1:], one, zero, LN_EPS)
            torch.addcmul(shift_parts[r], n, scale_parts[r], out=part)  # type: ignore[index]
            layer_n.append(n)
            layer_r.append(rstd)
        else:
            layer_n.append(None)
            layer_r.append(None)
    h.relu_()
    return layer_n, layer_r


def backward(tape: Tape, grad_out: torch.Tensor, params: bool = True, x_cols: slice | None = None,
             out: Sequence[torch.Tensor] | None = None) -> tuple[torch.Tensor | None, list[torch.Tensor] | None]:
    """d/dx and d/d(params) (in `forward`'s order) from dL/d(output) [M, B, out].

    Args:
        params: compute the parameters' gradients (else None).
        x_cols: compute d/dx for these input columns (else None): the actor step needs the
            critic's gradient with respect to the action alone.
        out: contiguous tensors shaped as the parameters (forward's order) to write their
            gradients into, e.g. views of an optimizer's flat gradient buffer; the returned list
            holds these same tensors. None: new tensors.
    """
    plan = tape.plan
    layers = plan.layers
    inputs, feature, weights, scales, w_out = tape.inputs, tape.feature, tape.weights, tape.scales, tape.w_out
    n_params = 2 * layers * (2 if plan.has_ln else 1) + 2
    if out is not None and len(out) != n_params:
        raise ValueError(f"backward: {len(out)} output tensors for {n_params} parameters")

    def dest(j: int) -> torch.Tensor | None:
        return None if out is None else out[j]

    grads_w: list[torch.Tensor] = [None] * layers  # type: ignore[list-item]
    grads_b: list[torch.Tensor] = [None] * layers  # type: ignore[list-item]
    grads_scale: list[torch.Tensor] = [None] * layers  # type: ignore[list-item]
    grads_shift: list[torch.Tensor] = [None] * layers  # type: ignore[list-item]
    outputs = [*inputs[1:], feature]

    def ln_saved(i: int) -> tuple[torch.Tensor | None, ...]:
        """Layer i's LayerNorm tensors the C kernel reads (none without LN parameters)."""
        return (scales[i], *tape.normed[i], *tape.rstds[i]) if plan.has_ln else ()

    def bias_grad(i: int, like: torch.Tensor) -> torch.Tensor:
        """Where layer i's bias gradient goes: its `out` view, else a new [M, 1, H] like `like` [M, B, H]."""
        return like.new_empty((like.shape[0], 1, like.shape[2])) if out is None else out[2 * i + 1]

    def grad_of(i: int, a: torch.Tensor, w_t: torch.Tensor) -> tuple[torch.Tensor, bool]:
        """a @ w_t, dL/d(layer i's output); and whether layer i's runs without LayerNorm had their
        ReLU backward (mask, bias gradient) in the product's store, where the C kernels take it."""
        if not (native.fused_stores() and native.gemm_usable(a, w_t)
                and native.usable(outputs[i], *ln_saved(i), *tape.masks[i])):
            return _mm(a, w_t), False
        if params:
            grads_b[i] = bias_grad(i, outputs[i])
        out_parts = plan.cut(outputs[i])
        fused = [(run.start, run.stop, native.GEMM_RELU_BACKWARD, out_parts[r], tape.masks[i][r],
                  grads_b[i][run.start : run.stop] if params else None)
                 for r, run in enumerate(plan.runs) if not run.layer_norm]
        return native._gemm(a, w_t, None, fused), bool(fused)

    def outer_grad() -> tuple[torch.Tensor, bool]:
        """dL/d(feature) from a one-output head (a critic's Q), grad_out · w_outᵀ; where the C kernel
        takes the last layer, its runs without LayerNorm get their ReLU backward in the same pass."""
        i = layers - 1
        if not (native.fused_stores() and native.usable(grad_out, w_out, feature, *ln_saved(i), *tape.masks[i])):
            return grad_out * w_out.transpose(1, 2), False
        grad = torch.empty_like(feature)
        if params:
            grads_b[i] = bias_grad(i, feature)
        for r, (run, g, gq, w, act) in enumerate(zip(plan.runs, plan.cut(grad), plan.cut(grad_out), plan.cut(w_out),
                                                     plan.cut(feature))):
            if run.layer_norm:
                torch.mul(gq, w.transpose(1, 2), out=g)
            else:
                native._relu_backward(g, act, tape.masks[i][r], grads_b[i][run.start : run.stop] if params else None,
                                      gq, w)
        return grad, True

    grad_w_out = _grad_w_out(feature, grad_out, dest(-2)) if params else None
    grad_b_out = torch.sum(grad_out, 1, keepdim=True, out=dest(-1)) if params else None
    done = False  # Whether `grad` has had its layer's ReLU backward (`grad_of`, `outer_grad`).
    if any(n is not None for n in tape.norms):  # Feature norm's backward comes before ReLU's.
        # d/d(feature); for one output (a critic) an outer product, as a broadcast multiply.
        grad = grad_out * w_out.transpose(1, 2) if w_out.shape[-1] == 1 else _mm(grad_out, w_out.transpose(1, 2))
    elif w_out.shape[-1] == 1:
        grad, done = outer_grad()
    else:
        grad, done = grad_of(layers - 1, grad_out, w_out.transpose(1, 2))
    for part, gpart, norm in zip(plan.cut(feature), plan.cut(grad), tape.norms):
        if norm is not None:
            # f = y/‖y‖: dy = (df − f·⟨f, df⟩)/‖y‖; below the floor the norm is a constant.
            dot = (part * gpart).sum(-1, keepdim=True).mul_(norm >= FN_EPS)
            gpart.sub_(part * dot).div_(norm.clamp_min(FN_EPS))
    grad_x = None
    for i in reversed(range(layers)):
        scale_parts = plan.cut(scales[i]) if plan.has_ln else None
        out_parts = plan.cut(outputs[i])
        # In place: `grad` is this pass's own (a fresh product), and writing into it spares a cold buffer.
        dz = grad
        if plan.has_ln and params:
            # Members without LayerNorm have a zero gradient for its (unused) parameters.
            grads_scale[i] = torch.zeros_like(scales[i]) if out is None else out[2 * layers + i].zero_()
            grads_shift[i] = torch.zeros_like(scales[i]) if out is None else out[3 * layers + i].zero_()
        # One decision per layer, as in `forward`: the C kernel takes every run (LayerNorm or not)
        # in one pass per row, with the bias gradient's column sums.
        if done or native.usable(grad, outputs[i], *ln_saved(i), *tape.masks[i]):
            if params and grads_b[i] is None:
                grads_b[i] = bias_grad(i, dz)
            for r, (run, dpart) in enumerate(zip(plan.runs, plan.cut(dz))):
                sl = slice(run.start, run.stop)
                if run.layer_norm:
                    sums = (grads_scale[i][sl], grads_shift[i][sl], grads_b[i][sl]) if params else None
                    native.ln_relu_backward(dpart, out_parts[r], tape.normed[i][r], tape.rstds[i][r],  # type: ignore[arg-type]
                                            scale_parts[r], tape.masks[i][r], sums)  # type: ignore[index]
                elif not done:
                    native.relu_backward(dpart, out_parts[r], tape.masks[i][r], grads_b[i][sl] if params else None)
        else:
            torch.ops.aten.threshold_backward.grad_input(grad, outputs[i], 0, grad_input=grad)
            for r, (run, dpart) in enumerate(zip(plan.runs, plan.cut(dz))):
                sl = slice(run.start, run.stop)
                if run.layer_norm:
                    n, rstd = tape.normed[i][r], tape.rstds[i][r]
                    assert n is not None and rstd is not None  # Saved for every LayerNorm run.
                    if params:
                        torch.sum(dpart * n, 1, keepdim=True, out=grads_scale[i][sl])
                        torch.sum(dpart, 1, keepdim=True, out=grads_shift[i][sl])
                    zero, one = _ln_rows(n)
                    dn = dpart.mul_(scale_parts[r])  # type: ignore[index]
                    dh = torch.ops.aten.native_layer_norm_backward(
                        dn, n, n.shape[-1:], zero, one, None, None, [True, False, False])[0]
                    torch.mul(dh, rstd, out=dpart)
                mask = tape.masks[i][r]
                if mask is not None:
                    dpart.mul_(mask)
            if params:
                grads_b[i] = torch.sum(dz, 1, keepdim=True, out=dest(2 * i + 1))
        if params:
            grads_w[i] = _mm(inputs[i].transpose(1, 2), dz, out=dest(2 * i))
        if i > 0:
            grad, done = grad_of(i - 1, dz, weights[i].transpose(1, 2))
        elif x_cols is not None:
            grad_x = _product(dz, weights[0][:, x_cols].transpose(1, 2))
    if not params:
        return grad_x, None
    param_grads: list[torch.Tensor] = []
    for w, b in zip(grads_w, grads_b):
        param_grads += [w, b]
    if plan.has_ln:
        param_grads += [*grads_scale, *grads_shift]
    param_grads += [grad_w_out, grad_b_out]  # type: ignore[list-item]
    return grad_x, param_grads


def _grad_w_out(feature: torch.Tensor, grad_out: torch.Tensor, dest: torch.Tensor | None) -> torch.Tensor:
    """featureᵀ @ grad_out [M, H, N], into `dest` if given; for a narrow N as (grad_outᵀ feature)ᵀ."""
    m, h, n = feature.shape[0], feature.shape[-1], grad_out.shape[-1]
    if n > NARROW:
        return _mm(feature.transpose(1, 2), grad_out, out=dest)
    if n == 1:  # [M, H, 1] and [M, 1, H] share one contiguous layout: write the product in place.
        into = torch.empty((m, h, 1), dtype=feature.dtype, device=feature.device) if dest is None else dest
        torch.bmm(grad_out.transpose(1, 2), feature, out=into.view(m, 1, h))
        return into
    y = torch.bmm(grad_out.transpose(1, 2), feature).transpose(1, 2)
    return y.contiguous() if dest is None else dest.copy_(y)


class MLPStack(torch.autograd.Function):
    """`forward` and `backward` as one autograd node: MLPStack.apply(plan, masks, x, *params).

    Gradients are computed only for inputs that require them (the actor step passes detached
    critic weights and gets d/dx alone).
    """

    @staticmethod
    def forward(ctx, plan: Plan, masks: Sequence[Sequence[torch.Tensor | None]], x: torch.Tensor,  # noqa: ANN001
                *params: torch.Tensor) -> torch.Tensor:
        out, tape = forward(plan, masks, x, params)
        # Autograd checks that none of these changed before backward, and frees them after it.
        ctx.save_for_backward(*tape.tensors())
        ctx.rest = (plan, masks, tape.normed, tape.rstds, tape.norms)
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):  # noqa: ANN001, ANN205
        plan, masks, normed, rstds, norms = ctx.rest
        tape = Tape.from_saved(plan, masks, ctx.saved_tensors, normed, rstds, norms)
        needs = ctx.needs_input_grad[2:]  # x, then params in order.
        grad_x, grads = backward(tape, grad_out, params=any(needs[1:]),
                                 x_cols=slice(None) if needs[0] else None)
        if grads is None:
            return (None, None, grad_x, *[None] * (len(needs) - 1))
        return (None, None, grad_x, *[g if need else None for g, need in zip(grads, needs[1:])])
