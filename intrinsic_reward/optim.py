"""The Adam of every small, frequent update: the off-policy agents' and the intrinsic
models' (DESIGN §1: cartpole_sim ← intrinsic_reward ← rl_agent, so it lives here)."""
import torch
from torch.optim.adam import adam


class FusedAdam:
    """Adam (Kingma & Ba, 2015) on a fixed list of parameters, one fused kernel per step via
    torch's functional ``torch.optim.adam.adam``: the numbers of ``torch.optim.Adam(fused=
    True)`` without the optimiser object's per-step bookkeeping, which for these networks
    costs more than the step itself (docs/benchmarks.md). For updates that are small and
    frequent: an off-policy update and an intrinsic model's. The state dict has
    torch.optim.Adam's layout, so either's checkpoint loads into the other."""

    def __init__(self, parameters, lr, betas=(0.9, 0.999), eps=1e-8):
        self.params = list(parameters)
        self.lr, self.betas, self.eps = float(lr), tuple(betas), float(eps)
        self.exp_avgs = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32) for _ in self.params]

    def zero_grad(self):
        for parameter in self.params:
            parameter.grad = None

    @torch.no_grad()
    def step(self):
        """One Adam step of every parameter that has a gradient (as torch.optim.Adam)."""
        live = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not live:
            return
        pick = lambda values: [values[i] for i in live]  # noqa: E731
        adam(pick(self.params), [self.params[i].grad for i in live], pick(self.exp_avgs),
             pick(self.exp_avg_sqs), [], pick(self.steps), fused=True, amsgrad=False,
             beta1=self.betas[0], beta2=self.betas[1], lr=self.lr, weight_decay=0.0,
             eps=self.eps, maximize=False)

    def state_dict(self):
        state = {i: {"step": step.clone(), "exp_avg": m.clone(), "exp_avg_sq": v.clone()}
                 for i, (step, m, v) in enumerate(zip(self.steps, self.exp_avgs,
                                                      self.exp_avg_sqs)) if step > 0}
        return {"state": state, "param_groups": [{
            "lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": 0.0,
            "amsgrad": False, "maximize": False, "params": list(range(len(self.params)))}]}

    def load_state_dict(self, state_dict):
        groups = state_dict["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError("optimizer state is for a different set of parameters")
        for i, tensors in enumerate(zip(self.steps, self.exp_avgs, self.exp_avg_sqs)):
            saved = state_dict["state"].get(i) or state_dict["state"].get(str(i))
            for tensor, key in zip(tensors, ("step", "exp_avg", "exp_avg_sq")):
                if saved is None:        # never stepped
                    tensor.zero_()
                else:
                    tensor.copy_(saved[key])
