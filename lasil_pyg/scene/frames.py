"""Agent frames: world <-> frame transforms and the frame heading.

Agent frame
    origin ``o`` = current position + isotropic Gaussian noise (``SceneConfig.origin_noise_std``,
    0 allowed), heading ``(c, s)`` = unit vector from ``o`` to the destination (the end of the
    route). World -> frame: ``p_f = R^T (p_w - o)`` with ``R = [[c, -s], [s, c]]``.
    Degenerate heading (destination within 1 m of the origin): the direction of the last
    observed displacement of at least 5 cm (current position minus the most recent valid
    earlier position that is that far away), else ``(1, 0)``.
"""

from __future__ import annotations

import torch
from torch import Tensor

_DEGENERATE_DEST_M = 1.0
_MIN_DISPLACEMENT_M = 0.05


# ---------------------------------------------------------------------------- frames
def _rot(heading: Tensor) -> tuple[Tensor, Tensor]:
    return heading[..., 0], heading[..., 1]


def _expand(t: Tensor, xy: Tensor) -> Tensor:
    """[N, 2] per-agent tensor -> broadcastable against xy [N, 2], [N, K, 2] or [S, N, K, 2]."""
    if xy.dim() == 2:
        return t
    return t.unsqueeze(-2)


def _plain(*ts: Tensor) -> bool:
    """No autograd through these tensors: the ``out=`` forms below may be used."""
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in ts))


def world_to_frame(xy: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    """World points -> agent frames: ``R^T (p - o)``.

    Args:
        xy: [N, 2], [N, K, 2] or [S, N, K, 2] world points (agent n in dim -3 / -2).
        origin: [N, 2] frame origins. heading: [N, 2] (cos, sin) of the frame x-axis.
    """
    xy, origin, heading = (torch.as_tensor(a) for a in (xy, origin, heading))
    o, h = _expand(origin, xy), _expand(heading, xy)
    d = xy - o
    c, s = _rot(h)
    if _plain(d, h):  # the same products and sums written in place (no stack): ~1.5x faster
        out = torch.empty_like(d)
        torch.mul(c, d[..., 0], out=out[..., 0]).add_(s * d[..., 1])
        torch.mul(c, d[..., 1], out=out[..., 1]).sub_(s * d[..., 0])
        return out
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def frame_to_world(xy: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    """Agent-frame points -> world: ``o + R p`` (shapes as in :func:`world_to_frame`)."""
    xy, origin, heading = (torch.as_tensor(a) for a in (xy, origin, heading))
    o, h = _expand(origin, xy), _expand(heading, xy)
    c, s = _rot(h)
    if _plain(xy, o, h) and xy.dim() >= o.dim() and all(
            b in (1, a) for a, b in zip(xy.shape[::-1], o.shape[::-1])):  # output: xy's shape
        out = torch.empty(xy.shape, dtype=torch.promote_types(torch.result_type(c, xy), o.dtype),
                          device=xy.device)
        torch.mul(c, xy[..., 0], out=out[..., 0]).sub_(s * xy[..., 1])
        torch.mul(s, xy[..., 0], out=out[..., 1]).add_(c * xy[..., 1])
        return out.add_(o)
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]],
                       dim=-1) + o


def _headings(origin: Tensor, dest: Tensor, past: Tensor, past_mask: Tensor) -> Tensor:
    """[N, 2] unit heading towards ``dest``; degenerate cases documented in the module.

    ``origin``, ``dest`` [N, 2], ``past`` [N, P, 2] (masked entries already replaced, any
    strides; or a function returning it, called only when needed), ``past_mask`` [N, P].
    The displacement fallback is worked out only for the rows that need it (destination
    within 1 m: rare), each row on its own as before.
    """
    d = dest - origin
    norm = d.norm(dim=-1, keepdim=True)
    out = d / norm.clamp_min(1e-9)  # to the destination
    deg = ~(norm[:, 0] > _DEGENERATE_DEST_M)  # NaN counts as degenerate, as in a where
    if bool(deg.any()):
        rows = torch.nonzero(deg).squeeze(1)
        past = past() if callable(past) else past
        out[rows] = _displacement_heading(past[rows], past_mask[rows])
    return out


def _displacement_heading(past: Tensor, past_mask: Tensor) -> Tensor:
    """[M, 2] the degenerate-case heading: current minus the most recent earlier valid point
    at least 5 cm away (unit), else ``(1, 0)``; ``past`` [M, P, 2], ``past_mask`` [M, P]."""
    disp = past[:, -1:, :] - past[:, :-1, :]  # [M, P-1, 2]
    dn = disp.norm(dim=-1)
    ok = past_mask[:, :-1] & (dn >= _MIN_DISPLACEMENT_M)
    rank = torch.where(ok, torch.arange(ok.shape[1], device=ok.device), -1)
    # max(dim).indices = argmax's first greatest index, much cheaper on CPU
    best = (rank.max(dim=1).indices if ok.shape[1]
            else torch.zeros(len(past), dtype=torch.long, device=past.device))
    has = ok.any(dim=1, keepdim=True)
    pick = disp[torch.arange(len(past), device=past.device), best]
    pick = pick / pick.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    unit_x = torch.zeros_like(pick)
    unit_x[:, 0] = 1.0
    return torch.where(has, pick, unit_x)
