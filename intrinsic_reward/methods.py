"""The thesis's intrinsic rewards (chapter 4), one interface, no ROS.

``method.rewards(obs, actions, next_obs) -> r_im`` computes the intrinsic reward of every
transition of a batch in one batched forward pass and then learns from the batch, so a
method improves as it sees more of the system. Both learn a forward model
Φ(s, a) → s′ (:class:`ForwardModel`).

- :class:`PredictionError` (eq. 4.2): R_im = (1/N_s) Σ clip(s′_Φ − s′, −1, 1)², minus the
  batch minimum, so the least surprising transition gets exactly 0 and none is negative.
- :class:`Surprisal` (eq. 4.3–4.4): P_Φ(s′|s, a) = N(Φ(s, a), σ_Φ) with σ_Φ learned;
  R_im = log P_Φ′(s′|s, a) − log P_Φ(s′|s, a) across the model update on this batch
  (Φ before, Φ′ after). Eq. 4.4's constant C is the C of eq. 4.1, applied once when the
  rewards are combined (:func:`combine`).
"""
import math

import numpy as np
import torch
from torch import nn

from intrinsic_reward.nets import gaussian_log_prob, mlp, standardised_log_prob
from intrinsic_reward.optim import FusedAdam

METHODS = ("prediction_error", "surprisal")
DEFAULTS = {"hidden": (32, 32), "activation": "ReLU", "lr": 1e-3, "model_epochs": 1,
            "mini_batch_size": 256}


class ForwardModel(nn.Module):
    """Φ(s, a) → s′, as s + f(s, a): the network f predicts the change s′ − s (which learns far
    faster; the model is still one of s′). With ``learn_std``, a learned per-dimension
    log σ_Φ (eq. 4.3)."""

    def __init__(self, obs_size, act_size, hidden, activation, learn_std=False):
        super().__init__()
        self.net = mlp([obs_size + act_size, *hidden, obs_size], activation)
        self.log_std = nn.Parameter(torch.zeros(obs_size)) if learn_std else None

    def forward(self, obs, actions):
        return obs + self.net(torch.cat([obs, actions], dim=-1))


class ModelBatch:
    """A batch as the models use it, built once: the network input (s, a) and the observed
    change s′ − s, so that s′_Φ − s′ = f(s, a) − (s′ − s)."""

    def __init__(self, obs, actions, next_obs):
        obs, actions, next_obs = (torch.as_tensor(a, dtype=torch.float32).reshape(len(a), -1)
                                  for a in (obs, actions, next_obs))
        self.inputs = torch.cat([obs, actions], dim=-1)
        self.change = next_obs - obs

    def __len__(self):
        return len(self.inputs)

    def rows(self, index):
        part = ModelBatch.__new__(ModelBatch)
        part.inputs, part.change = self.inputs[index], self.change[index]
        return part


class IntrinsicMethod:
    """Shared part: the model, its optimiser and seeded mini-batch training."""

    learn_std = False

    def __init__(self, obs_size, act_size, seed=0, **options):
        opts = {**DEFAULTS, **options}
        self.options = opts
        generator_seed = int(seed)
        torch.manual_seed(generator_seed)
        self.generator = torch.Generator().manual_seed(generator_seed)
        self.model = ForwardModel(obs_size, act_size, opts["hidden"], opts["activation"],
                                  self.learn_std)
        self.optimizer = FusedAdam(self.model.parameters(), lr=opts["lr"])

    def learn(self, batch):
        """``model_epochs`` passes of shuffled mini-batches over the batch."""
        n, size = len(batch), self.options["mini_batch_size"]
        for _ in range(self.options["model_epochs"]):
            order = torch.randperm(n, generator=self.generator)
            for start in range(0, n, size):
                self.scores_and_step(batch.rows(order[start:start + size]))

    @torch.no_grad()
    def scores_and_step(self, batch):
        """The batch's per-transition scores from one forward pass, then one Adam step on the
        model's loss. The loss's gradient with respect to the network output f(s, a) (and
        σ_Φ) is written out in :meth:`score_and_gradient`, and the network's by the chain
        rule written out (``MLP.backward``): no autograd graph, whose bookkeeping costs more
        than the arithmetic at these sizes (docs/benchmarks.md)."""
        predicted_change, kept = self.model.net.forward_keeping(batch.inputs)
        scores, output_gradient, log_std_gradient = self.score_and_gradient(
            predicted_change, batch)
        gradient_of = dict(zip(self.model.net.parameters(),
                               self.model.net.backward(kept, output_gradient)[0]))
        if log_std_gradient is not None:
            gradient_of[self.model.log_std] = log_std_gradient
        self.optimizer.step([gradient_of[parameter] for parameter in self.optimizer.params])
        return scores

    def scores_then_learn(self, batch):
        """The model's per-transition scores *before* it learns from the batch, then the
        learning. A batch that is one mini-batch learnt once (an off-policy update's
        batch) takes one forward pass for both; larger ones are scored, then learnt."""
        if self.options["model_epochs"] == 1 and len(batch) <= self.options["mini_batch_size"]:
            return self.scores_and_step(batch)
        with torch.no_grad():
            scores = self.score_and_gradient(self.model.net(batch.inputs), batch)[0]
        self.learn(batch)
        return scores

    def rewards(self, obs, actions, next_obs):
        """R_im of every transition (float64 NumPy), then the model learns from them."""
        raise NotImplementedError

    def score_and_gradient(self, predicted_change, batch):
        """(per-transition score, ∂loss/∂f of the training loss, ∂loss/∂log σ_Φ or None) for
        the network's predicted changes f(s, a) of a batch."""
        raise NotImplementedError

    def state_dict(self):
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state()}

    def load_state_dict(self, state):
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])


def clipped_error(prediction, target):
    """clip(s′_Φ − s′, −1, 1) per state dimension (eq. 4.2)."""
    return torch.clamp(prediction - target, -1.0, 1.0)


class PredictionError(IntrinsicMethod):
    """Eq. 4.2 with the batch-minimum baseline. The model is trained on the same clipped
    error (the thesis's "mean squared error clamped to [0, 1]"), as a Huber loss (δ = 1,
    mean over rows and dimensions) so that large errors still give a gradient."""

    def rewards(self, obs, actions, next_obs):
        error = self.scores_then_learn(ModelBatch(obs, actions, next_obs))
        return (error - error.min()).double().numpy()

    def score_and_gradient(self, predicted_change, batch):
        """With e = clip(f − (s′ − s), −1, 1) = clip(s′_Φ − s′, −1, 1): the score (1/N_s) Σ e²
        (eq. 4.2) and the Huber loss's gradient e / (B · N_s)."""
        error = clipped_error(predicted_change, batch.change)
        return error.pow(2).mean(-1), error / error.numel(), None


class Surprisal(IntrinsicMethod):
    """Eq. 4.3–4.4: the model's log-likelihood gain on each transition across one update.
    The model is trained on the mean negative log-likelihood."""

    learn_std = True

    def rewards(self, obs, actions, next_obs):
        batch = ModelBatch(obs, actions, next_obs)
        before = self.scores_then_learn(batch)
        with torch.inference_mode():
            after = self.log_prob(batch)
        return (after - before).double().numpy()

    def log_prob(self, batch):
        """log N(s′; Φ(s, a), σ_Φ²) = log N(s′ − s; f(s, a), σ_Φ²), summed over the state
        dimensions."""
        return gaussian_log_prob(batch.change, self.model.net(batch.inputs), self.model.log_std)

    def score_and_gradient(self, predicted_change, batch):
        """With z = (s′ − s − f)/σ: log P_Φ(s′|s, a) per transition, and the gradients of
        −(1/B) Σ log P: ∂/∂f = −z/(σ B), ∂/∂log σ = (1/B) Σ (1 − z²)."""
        log_std = self.model.log_std
        inverse_std = torch.exp(-log_std)
        z = (batch.change - predicted_change) * inverse_std
        return (standardised_log_prob(z, log_std), z * inverse_std * (-1.0 / len(z)),
                (1.0 - z * z).mean(0))


METHOD_CLASSES = {"prediction_error": PredictionError, "surprisal": Surprisal}


def make_method(name, obs_size, act_size, seed=0, **options):
    if name not in METHOD_CLASSES:
        raise ValueError(f"invalid intrinsic method {name!r}; valid values: {', '.join(METHODS)}")
    return METHOD_CLASSES[name](obs_size, act_size, seed, **options)


class RunningNormaliser:
    """Divides R_im by the running standard deviation of every R_im seen so far
    (Welford's algorithm; beyond the thesis, optional)."""

    def __init__(self):
        self.count, self.mean, self.m2 = 0, 0.0, 0.0

    def __call__(self, values):
        values = np.asarray(values, dtype=np.float64)
        for_batch = len(values)
        if for_batch:
            batch_mean = float(values.mean())
            batch_m2 = float(((values - batch_mean) ** 2).sum())
            total = self.count + for_batch
            delta = batch_mean - self.mean
            self.mean += delta * for_batch / total
            self.m2 += batch_m2 + delta * delta * self.count * for_batch / total
            self.count = total
        std = math.sqrt(self.m2 / self.count) if self.count > 1 else 1.0
        return values / (std if std > 1e-8 else 1.0)

    def state(self):
        return [self.count, self.mean, self.m2]

    def load(self, state):
        self.count, self.mean, self.m2 = int(state[0]), float(state[1]), float(state[2])


def scale_at(scale, decay, epoch):
    """C after ``epoch`` epochs of decay (thesis §4.1: reduce C over time), C·decay^epoch."""
    return scale * decay ** epoch


def combine(r_ex, r_im, scale):
    """R = R_ex + C · R_im   (eq. 4.1)."""
    return np.asarray(r_ex, dtype=np.float64) + scale * np.asarray(r_im, dtype=np.float64)


class IntrinsicRewarder:
    """The whole pipeline for one agent, the same in the IM node and in-process: the
    method's R_im, optional running normalisation, then eq. 4.1 with the batch's C."""

    def __init__(self, method, obs_size, act_size, seed=0, normalise=False, **options):
        self.method_name = method
        self.method = make_method(method, obs_size, act_size, seed, **options)
        self.normaliser = RunningNormaliser() if normalise else None

    def __call__(self, obs, actions, next_obs, r_ex, scale):
        """(r_im, r_aug) of one batch of transitions."""
        r_im = self.method.rewards(obs, actions, next_obs)
        if self.normaliser is not None:
            r_im = self.normaliser(r_im)
        return r_im, combine(r_ex, r_im, scale)

    def state_dict(self):
        state = {"method": self.method.state_dict()}
        if self.normaliser is not None:
            state["normaliser"] = self.normaliser.state()
        return state

    def load_state_dict(self, state):
        self.method.load_state_dict(state["method"])
        if self.normaliser is not None:
            self.normaliser.load(state["normaliser"])
