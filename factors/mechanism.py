"""The mechanism model the factors know: parameters and joints -> platform pose and Jacobian.

A factor never imports a particular mechanism; it is handed an object satisfying
:class:`MechanismModel`. Conventions (SPEC §1.4): the platform pose is T_base_M (4x4, metres)
and its Jacobian maps a parameter change to de = [dp; dphi], the change of the platform origin
and the small rotation ``log(R' R^T)``, both in the base frame, translation first.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class MechanismModel(Protocol):
    """Parameters (P,) and joints (N, J) -> (T_base_M (N, 4, 4), de/dparams (N, 6, P))."""

    @property
    def n_params(self) -> int:
        """Number of parameters P."""
        ...

    def pose_and_jacobian(
        self, params: np.ndarray, joints: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Platform poses and their parameter Jacobians at a batch of joint values."""
        ...


@dataclass(frozen=True)
class FreeSubset:
    """A model whose parameters are a subset of another's; the rest are held at fixed values.

    Attributes:
        model: The full model.
        free: Boolean mask over the full model's parameters, True where estimated. Shape (P,).
        fixed_values: Values of all the full model's parameters; the free entries are ignored.
            Shape (P,).
    """

    model: MechanismModel
    free: np.ndarray
    fixed_values: np.ndarray

    @property
    def n_params(self) -> int:
        return int(np.count_nonzero(self.free))

    def expand(self, params: np.ndarray) -> np.ndarray:
        """Full parameter vector (P,) from the free ones (P_free,)."""
        full = np.array(self.fixed_values, dtype=float)
        full[self.free] = params
        return full

    def pose_and_jacobian(self, params, joints):
        T, J = self.model.pose_and_jacobian(self.expand(params), joints)
        return T, J[..., self.free]
