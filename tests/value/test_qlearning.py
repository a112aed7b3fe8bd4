"""QLearning (Algorithm 2) on a tiny chain MDP against value iteration, and its batching."""

import pytest
import torch

from auv_torchrl.random import BatchedStreams
from auv_torchrl.value import QLearning

N_STATES, GOAL, GAMMA = 5, 4, 0.9  # states 0..4; actions left / stay / right; reward -1; 4 terminates


def chain_step(s, a):
    s_next = (s + a - 1).clamp(0, N_STATES - 1)
    return s_next, torch.full(s.shape, -1.0), s_next == GOAL


def value_iteration():
    Q = torch.zeros(N_STATES, 3, dtype=torch.float64)
    s = torch.arange(N_STATES)
    for _ in range(500):
        V = Q.max(-1).values.masked_fill(s == GOAL, 0.0)
        Q = torch.stack([-1 + GAMMA * V[chain_step(s, torch.full_like(s, a))[0]] for a in range(3)], -1)
    return Q


def train(n_runs, n_envs, steps, first_run=0, seed=0):
    ql = QLearning(
        grid_shape=(N_STATES,),
        low=(0.0,),
        high=(float(N_STATES),),
        n_actions=3,
        epsilon=0.5,
        gamma=GAMMA,
        alpha=0.5,
        batch_shape=(n_runs,),
        dtype=torch.float64,
        streams=BatchedStreams((n_runs,), seed, first=first_run),
    )
    streams = BatchedStreams((n_runs, n_envs), seed + 1, first=first_run * n_envs)
    s = (torch.arange(n_envs) % GOAL).expand(n_runs, n_envs).clone()
    for t in range(steps):
        obs = (s.double() + 0.5).unsqueeze(-1)
        a = ql.act(obs, streams)
        s_next, r, term = chain_step(s, a)
        ql.update(obs, a, r, (s_next.double() + 0.5).unsqueeze(-1), term)
        s = torch.where(term, (t + torch.arange(n_envs)) % GOAL, s_next)
    return ql


def test_converges_to_the_bellman_optimum():
    ql = train(n_runs=3, n_envs=4, steps=600)
    truth = value_iteration()[:GOAL]
    torch.testing.assert_close(ql.table[:, :GOAL], truth.expand(3, GOAL, 3), atol=1e-6, rtol=0)
    greedy = ql.greedy(torch.arange(GOAL, dtype=torch.float64).add(0.5).reshape(1, GOAL, 1).expand(3, GOAL, 1))
    assert (greedy == 2).all()  # always move right


def test_a_run_is_the_same_alone_or_among_others():
    together = train(n_runs=3, n_envs=2, steps=40)
    alone = train(n_runs=1, n_envs=2, steps=40, first_run=2)
    torch.testing.assert_close(alone.table[0], together.table[2])


def test_discretisation_clamps_and_update_is_algorithm_2():
    ql = QLearning(grid_shape=(180, 150), batch_shape=(2,))
    assert ql.table.shape == (2, 180, 150, 3) and 0 <= float(ql.table.min()) and float(ql.table.max()) <= 1
    obs = torch.tensor([[[-1.2, -0.07], [0.5, 0.07]], [[-5.0, 1.0], [0.0, 0.0]]])
    cells = ql.cell(obs)
    assert cells[0, 0] == 0 and cells[0, 1] == 180 * 150 - 1 and cells[1, 0] == 149  # clamped to the box
    q_before = ql.values(obs).clone()
    a = torch.tensor([[0, 2], [1, 1]])
    r = torch.tensor([[-1.0, 1.0], [-1.0, -1.0]])
    nxt = torch.tensor([[[-1.19, -0.06], [0.5, 0.07]], [[0.1, 0.01], [0.2, 0.02]]])
    term = torch.tensor([[False, True], [False, False]])
    target = r + 0.95 * ql.values(nxt).max(-1).values * (~term)
    ql.update(obs, a, r, nxt, term)
    q_new = q_before.gather(-1, a.unsqueeze(-1)).squeeze(-1) * 0.5 + 0.5 * target
    torch.testing.assert_close(ql.values(obs).gather(-1, a.unsqueeze(-1)).squeeze(-1), q_new)
    with pytest.raises(ValueError, match="observation: expected shape"):
        ql.cell(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="reward: contains NaN"):
        ql.update(obs, a, torch.full((2, 2), float("nan")), nxt, term)
    with pytest.raises(ValueError, match="epsilon"):
        QLearning(epsilon=2.0)


def test_random_initial_table_from_streams_does_not_depend_on_the_block_size():
    small = QLearning(grid_shape=(30, 20), batch_shape=(2,), streams=BatchedStreams((2,), 3, block=256))
    big = QLearning(grid_shape=(30, 20), batch_shape=(2,), streams=BatchedStreams((2,), 3, block=30 * 20 * 3))
    torch.testing.assert_close(small.table, big.table)
    assert not torch.equal(small.table[0], small.table[1])


def test_sgd_on_the_loss_gradient_is_the_in_place_update():
    """SGD(lr=alpha) on QLearningLoss's sparse gradient gives exactly update()'s table (distinct cells), and the
    actor's uniforms give epsilon-greedy actions."""
    from tensordict import TensorDict

    from auv_torchrl.value import QLearningActor, QLearningLoss

    a = QLearning(
        grid_shape=(N_STATES,),
        low=(0.0,),
        high=(float(N_STATES),),
        alpha=0.3,
        batch_shape=(2,),
        streams=BatchedStreams((2,), 1),
        dtype=torch.float64,
    )
    b = QLearning(
        grid_shape=(N_STATES,),
        low=(0.0,),
        high=(float(N_STATES),),
        alpha=0.3,
        batch_shape=(2,),
        streams=BatchedStreams((2,), 1),
        dtype=torch.float64,
    )
    obs = torch.tensor([[[0.5], [2.5]], [[1.5], [3.5]]], dtype=torch.float64)
    td = TensorDict({"observation": obs}, [2, 2])
    QLearningActor(b).sample_from_uniforms(td, torch.tensor([[[0.9, 0.0], [0.1, 0.99]], [[0.9, 0.5], [0.1, 0.4]]]))
    greedy = b.greedy(obs)
    assert td["action"][0, 0] == greedy[0, 0] and td["action"][0, 1] == 2 and td["action"][1, 1] == 1
    s_next, r, term = chain_step((obs[..., 0] - 0.5).long(), td["action"])
    td["next"] = TensorDict(
        {
            "observation": s_next.double().add(0.5).unsqueeze(-1),
            "reward": r.unsqueeze(-1),
            "terminated": term.unsqueeze(-1),
        },
        [2, 2],
    )
    loss = QLearningLoss(b)
    opt = torch.optim.SGD(loss.parameters(), lr=b.alpha)
    (grad,) = loss.online_gradient(td)
    assert grad.is_sparse and grad.shape == b.table.shape
    loss.ql.table.grad = grad
    opt.step()
    a.update(obs, td["action"], r, s_next.double().add(0.5).unsqueeze(-1), term)
    torch.testing.assert_close(b.table, a.table, rtol=1e-15, atol=1e-15)  # SGD rounds alpha * td once more


def test_the_batched_runners_qlearning_step_is_one_graph_without_host_reads():
    # what the recipe compiles (6.1): K fused steps of the env, epsilon-greedy actions, the in-graph Q-learning
    # step and the episode bookkeeping trace to one graph (no break, so no host sync inside it)
    from auv_torchrl.envs.mountain_car import P_MAX, P_MIN, V_MAX, V_MIN, MountainCarEnv
    from auv_torchrl.training.runner import BatchedRunner, Learner
    from auv_torchrl.value import QLearningActor, QLearningLoss

    ql = QLearning((18, 15), (P_MIN, V_MIN), (P_MAX, V_MAX), batch_shape=(2,), streams=BatchedStreams((2,), 0))
    learner = Learner(QLearningActor(ql), QLearningLoss(ql), torch.optim.SGD([ql.table], lr=ql.alpha))
    runner = BatchedRunner(MountainCarEnv(), learner, runs=2, envs=3, episodes=5, block=8, fuse=4, compile=False)
    runner.compiled, runner._lrs = True, [[ql.alpha]]  # the compiled path's in-graph SGD step, traced eagerly
    u = runner.streams.uniform(8, runner.n_uniforms + runner.env.start_uniforms)
    explanation = torch._dynamo.explain(runner._steps)(u[:, :, :4])
    assert explanation.graph_break_count == 0 and explanation.graph_count == 1, explanation.break_reasons
