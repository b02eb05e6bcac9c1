"""The Adam of every small, frequent update: the off-policy agents' and the intrinsic
models' (DESIGN §1: cartpole_sim ← intrinsic_reward ← rl_agent, so it lives here)."""
import torch


class FusedAdam:
    """Adam (Kingma & Ba, 2015) on a fixed list of parameters in one fused kernel
    (``torch._fused_adam_``, the kernel of ``torch.optim.Adam(fused=True)``), without the
    optimiser object's per-step bookkeeping, which for these networks costs more than the
    step itself: grouping the tensors by device and one step counter per parameter bumped
    by its own operation (docs/benchmarks.md). Here the counters are views of one tensor,
    bumped by one ``add_``. For updates that are small and frequent: an off-policy update
    and an intrinsic model's. The state dict has torch.optim.Adam's layout, so either's
    checkpoint loads into the other."""

    def __init__(self, parameters, lr, betas=(0.9, 0.999), eps=1e-8):
        self.params = list(parameters)
        self.lr, self.betas, self.eps = float(lr), tuple(betas), float(eps)
        self.exp_avgs = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in self.params]
        self._step_counts = torch.zeros(len(self.params), dtype=torch.float32)
        self.steps = list(self._step_counts.unbind())     # views: one add_ bumps them all

    @torch.no_grad()
    def step(self, grads):
        """One Adam step of every parameter with its gradient in ``grads`` (one per
        parameter, in order: what ``MLP.backward`` or ``torch.autograd.grad`` gives)."""
        self._step_counts.add_(1.0)
        torch._fused_adam_(self.params, list(grads), self.exp_avgs, self.exp_avg_sqs, [],
                           self.steps, lr=self.lr, beta1=self.betas[0], beta2=self.betas[1],
                           weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False)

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
                elif torch.as_tensor(saved[key]).shape != tensor.shape:
                    raise ValueError(f"optimizer state {i} {key} has shape "
                                     f"{tuple(torch.as_tensor(saved[key]).shape)}, its "
                                     f"parameter's is {tuple(tensor.shape)}")
                else:
                    tensor.copy_(saved[key])
