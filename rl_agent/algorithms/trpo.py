"""Trust Region Policy Optimization (thesis §3.2.3, eq. 3.12–3.15), no ROS."""
import math

import torch

from rl_agent.algorithms.networks import (flat_grad, flat_parameters, gaussian_kl,
                                          set_flat_parameters)
from rl_agent.algorithms.on_policy import OnPolicyAgent


def conjugate_gradient(matrix_vector_product, b, iterations, tolerance=1e-10):
    """x ≈ H⁻¹ b for symmetric positive-definite H given only v ↦ H v."""
    x = torch.zeros_like(b)
    residual = b.clone()
    direction = b.clone()
    residual_sq = residual @ residual
    for _ in range(iterations):
        if residual_sq < tolerance:
            break
        h_direction = matrix_vector_product(direction)
        step = residual_sq / (direction @ h_direction)
        x += step * direction
        residual -= step * h_direction
        new_residual_sq = residual @ residual
        direction = residual + (new_residual_sq / residual_sq) * direction
        residual_sq = new_residual_sq
    return x


def fisher_vector_product(mean_kl, module, vector, damping):
    """(H + damping·I) x with H x = ∇_θ((∇_θ D̄_KL(θ ‖ θ_k))ᵀ x)   (eq. 3.15)."""
    kl_grad = flat_grad(mean_kl(), module, create_graph=True)
    return flat_grad(kl_grad @ vector, module) + damping * vector


class TRPO(OnPolicyAgent):
    """Natural-gradient step of size √(2δ / x̂ᵀĤx̂) (eq. 3.13), backtracked by α^j until
    the surrogate improves and D̄_KL(θ_old ‖ θ_new) ≤ δ (eq. 3.14)."""

    def update_policy(self, obs, actions, old_log_probs, advantages):
        cfg = self.config
        with torch.no_grad():
            mean_old, log_std_old = self.policy(obs)

        def surrogate():
            """Ê_t[π_θ(a|s) / π_θold(a|s) · Â_t], eq. 3.12's first term."""
            return (torch.exp(self.policy.log_prob(obs, actions) - old_log_probs)
                    * advantages).mean()

        def mean_kl():
            mean, log_std = self.policy(obs)
            return gaussian_kl(mean_old, log_std_old, mean, log_std).mean()

        objective = surrogate()
        gradient = flat_grad(objective, self.policy)
        direction = conjugate_gradient(
            lambda v: fisher_vector_product(mean_kl, self.policy, v, cfg["damping"]),
            gradient, cfg["cg_iters"])
        curvature = direction @ fisher_vector_product(mean_kl, self.policy, direction,
                                                      cfg["damping"])
        full_step = math.sqrt(2.0 * cfg["delta"] / (float(curvature) + 1e-12)) * direction
        old_parameters = flat_parameters(self.policy)
        for j in range(cfg["max_j"]):
            set_flat_parameters(self.policy, old_parameters + cfg["alpha"] ** j * full_step)
            with torch.no_grad():
                kl, improvement = float(mean_kl()), float(surrogate() - objective)
            if kl <= cfg["delta"] and improvement > 0:
                return {"kl": kl, "surrogate_gain": improvement, "line_search_steps": j + 1}
        set_flat_parameters(self.policy, old_parameters)
        return {"kl": 0.0, "surrogate_gain": 0.0, "line_search_steps": cfg["max_j"] + 1}
