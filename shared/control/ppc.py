"""The paper's adaptive fuzzy prescribed performance controller (16), (25) and its PPC-free twin."""

from __future__ import annotations

from .base import AdaptiveFuzzy, Controller, PeerState
from .funnel import Funnel


class PPC(Controller):
    """tau_i = -k_i2 dx + W^T phi(Z) - (1/rho) R' eps - dx / (|dx| + exp(-kappa t)) theta   (25)."""

    kind = "ppc"

    def __init__(self, funnel: Funnel, dt: float, k1, k2, adaptive: AdaptiveFuzzy):
        super().__init__(funnel, dt)
        self.k1 = tuple(k1)
        self.k2 = tuple(k2)
        self.ad = adaptive

    def update(self, t, q, dq, peer: PeerState):
        f = self.funnel
        e = self.errors(t, q, peer)
        rho = self.rho
        drho_over_rho = f.drho(t) / rho
        eps, dR, clamped = [0.0, 0.0], [0.0, 0.0], [False, False]
        for j in (0, 1):
            x, clamped[j] = f.clamp(e[j] / rho, self.branch[j])
            eps[j] = f.R(x, self.branch[j])  # (11)
            dR[j] = f.dR(x, self.branch[j])
        self.eps, self.clamped = (eps[0], eps[1]), (clamped[0], clamped[1])
        # (16): x2d = -k1 R'^-1 rho eps + dq_j(t - T_j) + (drho / rho) e
        x2d = [-self.k1[j] / dR[j] * rho * eps[j] + peer.dq[j] + drho_over_rho * e[j] for j in (0, 1)]
        dx = (dq[0] - x2d[0], dq[1] - x2d[1])
        Z = (*peer.ddq, *peer.dq, *peer.q, *dq, *q)
        wphi, rob = self.ad.terms(t, Z, dx[0], dx[1], self.frozen)
        self.theta, self.W_norm = self.ad.theta, self.ad.W_norm
        return tuple(
            -self.k2[j] * dx[j] + wphi[j] - dR[j] * eps[j] / rho - rob[j] for j in (0, 1)
        )  # (25)


class AFConsistent(Controller):
    """What (16), (25) reduce to with eps = e, rho = 1, drho = 0, R' = I (SPEC §6):

    dx = v + k1 e, v = dq_i - dq_j(t - T_j);  tau = -k2 dx + W^T phi - e - dx / (|dx| + e^-kt) theta.
    """

    kind = "af_consistent"

    def __init__(self, funnel: Funnel, dt: float, k1, k2, adaptive: AdaptiveFuzzy):
        super().__init__(funnel, dt)
        self.k1 = tuple(k1)
        self.k2 = tuple(k2)
        self.ad = adaptive

    def update(self, t, q, dq, peer: PeerState):
        e = self.errors(t, q, peer)
        dx = tuple(dq[j] - peer.dq[j] + self.k1[j] * e[j] for j in (0, 1))
        Z = (*peer.ddq, *peer.dq, *peer.q, *dq, *q)
        wphi, rob = self.ad.terms(t, Z, dx[0], dx[1], self.frozen)
        self.theta, self.W_norm = self.ad.theta, self.ad.W_norm
        return tuple(-self.k2[j] * dx[j] + wphi[j] - e[j] - rob[j] for j in (0, 1))
