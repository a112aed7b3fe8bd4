"""Properties every chapter-2 loss shares: a run's update does not depend on the other runs of its batch,
and the state_dict resumes a learner identically."""

import pytest
import torch

from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives.actor_critic import ActorCriticLoss, TracedActorCriticLoss
from auv_torchrl.objectives.compatible import CompatibleLoss
from auv_torchrl.objectives.enac import ENACLoss
from auv_torchrl.objectives.natural_gradient import NaturalGradientLoss
from auv_torchrl.objectives.reinforce import REINFORCELoss
from auv_torchrl.objectives.td_lambda import TDLambdaLoss
from auv_torchrl.objectives.vaps import VAPSLoss
from tests.objectives import lqr_exact as ex

LOSSES = {
    "td_lambda": lambda a, R: TDLambdaLoss(QuadraticFeatures(2), R, 0.7, 0.9, dtype=torch.float64),
    "reinforce": lambda a, R: REINFORCELoss(a, 0.8, gamma=0.2, baseline=-1.0),
    "natural_gradient": lambda a, R: NaturalGradientLoss(a, 0.9),
    "enac": lambda a, R: ENACLoss(a, gamma=0.9, beta=0.5),
    "compatible": lambda a, R: CompatibleLoss(a, QuadraticFeatures(2), lmbda=0.5),
    "actor_critic": lambda a, R: ActorCriticLoss(a, QuadraticFeatures(2), critic_lmbda=0.3),
    "traced_ac": lambda a, R: TracedActorCriticLoss(a, QuadraticFeatures(2), 0.8),
    "vaps": lambda a, R: VAPSLoss(a, QuadraticFeatures(3), beta=0.3),
}


def make(name, n):
    """A loss over n runs (n = None: an ordinary, unbatched actor), its actor and every trainable tensor."""
    R = () if n is None else (n,)
    pol = LinearGaussian(2, 1, sigma2=0.3, learn_sigma=True, batch_shape=R, dtype=torch.float64)
    actor = PolicyActor(pol)
    loss = LOSSES[name](actor, torch.Size(R))
    return loss, actor, list(dict.fromkeys([*actor.parameters(), *loss.parameters()]))


def data(n, T, seed, actor):
    """Random transitions with the actor's actions and a next action (SARSA's a_{t+1}, for VAPS)."""
    td = ex.random_batch(n, T, seed, actor)
    td["next", "action"] = torch.randn(n, T, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    return td


def objective(out):
    return sum(out[k] for k in out.keys() if k.startswith("loss_"))


@pytest.mark.parametrize("name", list(LOSSES))
def test_each_run_of_a_batch_updates_as_if_alone(name):
    n, T = 3, 40
    loss, actor, params = make(name, n)
    with torch.no_grad():
        for p in params:
            p.normal_(0.0, 0.5)
    td = data(n, T, seed=11, actor=actor)
    state = {k: v.clone() for k, v in loss.state_dict().items()}  # before the batch moves any statistic
    grads = torch.autograd.grad(objective(loss(td)), params, allow_unused=True)
    for r in range(n):
        alone, _, alone_params = make(name, None)
        alone.load_state_dict({k: v[r] if v.dim() > 0 and v.shape[0] == n else v for k, v in state.items()})
        got = torch.autograd.grad(objective(alone(td[r])), alone_params, allow_unused=True)
        for g_batch, g_alone in zip(grads, got):
            if g_batch is None:
                assert g_alone is None
            else:
                torch.testing.assert_close(g_batch[r], g_alone)


@pytest.mark.parametrize("name", [k for k in LOSSES if k not in ("natural_gradient", "enac")])
def test_state_dict_round_trip_resumes_the_online_form_identically(name):
    n, T = 2, 12
    first, actor, _ = make(name, n)
    td = data(n, T, seed=12, actor=actor)
    for t in range(T // 2):
        first.online_step(td[:, t])
    second, _, _ = make(name, n)
    second.load_state_dict(first.state_dict())
    for t in range(T // 2, T):
        a, b = first.online_step(td[:, t]), second.online_step(td[:, t])
        for key in a.keys():
            torch.testing.assert_close(a[key], b[key])


def test_enac_statistics_resume_identically():
    n = 2
    first, actor, _ = make("enac", n)
    td = data(n, 60, seed=13, actor=actor)
    first(td[:, :30])
    second, _, _ = make("enac", n)
    second.load_state_dict(first.state_dict())
    torch.testing.assert_close(first(td[:, 30:])["w"], second(td[:, 30:])["w"])
