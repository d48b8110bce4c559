"""Dempster's rule on the frame {O, F} (occupied, free): bodies of evidence (m(O), m(F), m(Omega)).

`combine` combines two bodies elementwise, `combine_all` all sources of each group at once in
closed form (products of commonalities, in log space), and `masses_from_log_commonalities`
normalises such products (shared with `bivo.models.fusion.fuse`); total conflict gives the
vacuous mass.
"""

from __future__ import annotations

import torch

Masses = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def combine(
    m_o1: torch.Tensor,
    m_f1: torch.Tensor,
    m_om1: torch.Tensor,
    m_o2: torch.Tensor,
    m_f2: torch.Tensor,
    m_om2: torch.Tensor,
) -> Masses:
    """Dempster's rule for two bodies of evidence on {O, F}, elementwise (broadcasting).

    K = m1F m2O + m1O m2F; m(O) = (m1O m2Om + m1Om m2O + m1O m2O) / (1 - K), m(F) likewise,
    m(Omega) = m1Om m2Om / (1 - K). Where K = 1 (total conflict) the result is vacuous (0, 0, 1).
    """
    k = m_f1 * m_o2 + m_o1 * m_f2
    norm = 1.0 - k
    conflict = norm <= 0
    norm = torch.where(conflict, torch.ones_like(norm), norm)
    m_o = (m_o1 * m_om2 + m_om1 * m_o2 + m_o1 * m_o2) / norm
    m_f = (m_f1 * m_om2 + m_om1 * m_f2 + m_f1 * m_f2) / norm
    m_om = m_om1 * m_om2 / norm
    zero = torch.zeros_like(m_o)
    return (
        torch.where(conflict, zero, m_o),
        torch.where(conflict, zero, m_f),
        torch.where(conflict, torch.ones_like(m_om), m_om),
    )


def masses_from_log_commonalities(l_o: torch.Tensor, l_f: torch.Tensor, l_om: torch.Tensor) -> Masses:
    """Normalised masses from log Q_O, log Q_F, log Q_Omega (-inf allowed); vacuous on total conflict."""
    top = torch.maximum(l_o, l_f)
    conflict = torch.isneginf(top)  # Q_O = Q_F = 0
    top = torch.where(conflict, torch.zeros_like(top), top)
    # After the shift max(q_o, q_f) = 1, so z >= 1 below: no underflow, no division by ~0.
    q_o, q_f, q_om = torch.exp(l_o - top), torch.exp(l_f - top), torch.exp(l_om - top)
    # Q_O - Q_Om without cancellation; 0 where Q_O = 0 (then Q_Om = 0 too, and the difference of
    # two -inf logs would be NaN). The clamp absorbs rounding where Q_O = Q_Om (all drivers p = 0).
    zero = torch.zeros_like(q_o)
    a_o = torch.where(torch.isneginf(l_o), zero, -q_o * torch.expm1(l_om - l_o)).clamp_min(0.0)
    a_f = torch.where(torch.isneginf(l_f), zero, -q_f * torch.expm1(l_om - l_f)).clamp_min(0.0)
    inv_z = torch.where(conflict, zero, 1.0 / (a_o + a_f + q_om))
    return a_o * inv_z, a_f * inv_z, torch.where(conflict, torch.ones_like(q_om), q_om * inv_z)


def combine_all(
    m_o: torch.Tensor,
    m_f: torch.Tensor,
    m_om: torch.Tensor,
    group: torch.Tensor | None = None,
    num_groups: int | None = None,
) -> Masses:
    """Dempster's rule over all sources of each group at once, in closed form (below).

    ``m_o, m_f, m_om`` [N, ...]: N sources; ``group`` [N] int: the group (frame) of each source,
    default all in group 0; returns masses [G, ...] with G = ``num_groups`` (default
    max(group) + 1). A group with no source gets the vacuous mass (0, 0, 1); a totally
    conflicting group too.

    Closed form for n sources (why no loop over drivers is needed):

    Write the commonalities of a source i as q_i(O) = m_i(O) + m_i(Omega), q_i(F) = m_i(F) + m_i(Omega),
    q_i(Omega) = m_i(Omega). For two sources

        q_1(O) q_2(O) = m1O m2O + m1O m2Om + m1Om m2O + m1Om m2Om = num(mO) + num(mOm),
        q_1(Omega) q_2(Omega) = m1Om m2Om = num(mOm),

    where num(.) are the numerators of Dempster's rule; likewise for F, and (masses summing to 1)
    1 - K = num(mO) + num(mF) + num(mOm). So the unnormalised combination multiplies commonalities,
    and Dempster's rule is that product followed by one positive per-cell rescaling. The product is
    associative and commutative and a rescaling commutes with it, so normalising once at the end
    equals normalising after every pairwise step. For all n sources of a cell:

        Q_O = prod_i q_i(O),   Q_F = prod_i q_i(F),   Q_Om = prod_i q_i(Omega),
        Z = Q_O + Q_F - Q_Om  (= 1 - K of the whole combination),
        m(O) = (Q_O - Q_Om) / Z,   m(F) = (Q_F - Q_Om) / Z,   m(Omega) = Q_Om / Z.

    A vacuous source has q = 1 for all three, so cells outside a driver's grid drop out exactly.
    The products are taken as sums of logs over the drivers of each frame (one ``index_add_`` over
    the whole batch), shifted by L = max(log Q_O, log Q_F) before exponentiating: then Z >= 1 and
    nothing underflows however many drivers overlap. Q_O - Q_Om is evaluated as
    Q_O * (-expm1(log Q_Om - log Q_O)), which avoids cancellation when the drivers are nearly vacuous.

    Total conflict (K = 1):

    Dempster's rule is undefined when Z = 0. Because Q_Om <= min(Q_O, Q_F), Z = 0 exactly when
    Q_O = Q_F = 0: some source is certain of "free" (m(F) = 1) and some source is certain of
    "occupied" (m(O) = 1), which needs evidence = 1. We then return the vacuous mass (m(Omega) = 1,
    P = 0.5): fully contradictory certain sources leave the cell unknown, which is also what Yager's
    rule gives there (the conflicting mass goes to Omega). `combine` applies the same rule to a pair.
    `combine_all` applies it to the joint combination, which keeps the result independent of the
    order of the drivers; a chain of pairwise `combine` calls that hits total conflict part-way would
    instead let the sources after that step decide, and so depend on the order.
    """
    n = m_o.shape[0]
    if group is None:
        group = torch.zeros(n, dtype=torch.long, device=m_o.device)
    group = torch.as_tensor(group, device=m_o.device).long()
    if group.shape != (n,):
        raise ValueError(f"group must be [N] with N = {n}, got {tuple(group.shape)}")
    if num_groups is None:
        num_groups = int(group.max()) + 1 if n else 1
    if n and not (0 <= int(group.min()) and int(group.max()) < num_groups):
        raise ValueError(f"group indices must be in [0, {num_groups}), got [{int(group.min())}, {int(group.max())}]")
    cell_shape = tuple(m_o.shape[1:])
    # Log commonalities per source, summed per group: log Q = sum_i log q_i (-inf where q_i = 0).
    logs = torch.stack((torch.log(m_o + m_om), torch.log(m_f + m_om), torch.log(m_om)), dim=1)
    totals = torch.zeros((num_groups, 3, *cell_shape), dtype=logs.dtype, device=logs.device)
    totals.index_add_(0, group, logs)
    return masses_from_log_commonalities(*totals.unbind(1))
