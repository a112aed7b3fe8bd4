"""GPOMDPLoss and NACLoss in an ordinary TorchRL loop: a collector on a plain gymnasium env."""

from __future__ import annotations

import torch


def train_on_gym(algorithm: str = "gpomdp", env_name: str = "Pendulum-v1", total_frames: int = 600,
                 frames_per_batch: int = 200, alpha: float | None = None, seed: int = 0) -> list[dict]:
    """Learn a linear Gaussian policy (sigma^2 = 0.1) on ``env_name`` with a ``Collector``.

    ``"gpomdp"``: the batch surrogate over each collected ``[T]`` batch (lambda = 0.9), one SGD step per
    batch. ``"nac"``: the batch is fed to ``NACLoss`` in time order (quadratic critic, 6.3.3 settings);
    the SGD step applies the accumulated actor steps. ``alpha`` defaults to 1e-4 (GPOMDP: Pendulum's
    rewards are large) and 0.01 (NAC, 6.3.3). Returns per-batch diagnostics.

    Example (the README's)::

        from torchrl.collectors import Collector
        from torchrl.envs import GymEnv, InitTracker, TransformedEnv
        from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
        from auv_torchrl.objectives import GPOMDPLoss, NACLoss

        env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
        actor = PolicyActor(LinearGaussian(3, 1, sigma2=0.1))
        loss = GPOMDPLoss(actor, lmbda=0.9)            # or NACLoss(actor, QuadraticFeatures(3))
        opt = torch.optim.SGD(actor.parameters(), lr=1e-4)
        for batch in Collector(env, actor, frames_per_batch=200, total_frames=600):
            out = loss(batch)
            (out["loss_objective"] if "loss_objective" in out else out["loss_actor"]).backward()
            opt.step(); opt.zero_grad()
    """
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv

    from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
    from auv_torchrl.objectives import GPOMDPLoss, NACLoss

    if algorithm not in ("gpomdp", "nac"):
        raise ValueError(f"algorithm: expected 'gpomdp' or 'nac', got {algorithm!r}")
    torch.manual_seed(seed)
    env = TransformedEnv(GymEnv(env_name), InitTracker())
    env.set_seed(seed)
    n_obs, n_act = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    actor = PolicyActor(LinearGaussian(n_obs, n_act, sigma2=0.1, init_bound=0.1))
    loss = GPOMDPLoss(actor, lmbda=0.9) if algorithm == "gpomdp" else NACLoss(actor, QuadraticFeatures(n_obs))
    opt = torch.optim.SGD(actor.parameters(), lr=alpha or (1e-4 if algorithm == "gpomdp" else 0.01))
    collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=total_frames)
    history = []
    for batch in collector:
        out = loss(batch)
        (out["loss_objective"] if algorithm == "gpomdp" else out["loss_actor"]).backward()
        opt.step()
        opt.zero_grad()
        history.append({"frames": batch.numel(), "mean_reward": batch["next", "reward"].mean().item(),
                        "K": actor.policy.K.detach().clone(),
                        "steps": int(out["stepped"].sum()) if algorithm == "nac" else None})
    collector.shutdown()
    return history
