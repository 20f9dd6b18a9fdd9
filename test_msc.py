"""Tests for msc_a3c.py and the Battle map: hand-computed numbers, a learning test on a tiny
environment, real ViZDoom runs, and the faults a long run must survive.

    python -m pytest -q -n 2 test_msc.py      # two at once (pytest-xdist); each test has a deadline (pytest-timeout)
"""
import collections
import contextlib
import csv
import ctypes
import glob
import gzip
import json
import math
import os
import re

os.environ.setdefault("OMP_NUM_THREADS", "1")   # as msc_a3c.py: torch's own threads fight the workers on few cores
import shutil
import signal
import subprocess
import sys
import threading
import time
import types

import numpy as np
import pytest
import pytest_timeout  # noqa: F401 - required: without it the deadline below would silently not hold
import torch
import torch.nn.functional as F
import vizdoom

import msc_a3c as msc

BUILT_IN_TASKS = dict(msc.TASKS)

# pytest-timeout's thread method: a test past its deadline is failed and its worker process ended, even where it waits
# in C (an engine's start, a join) where the signal method could not reach it; the suite goes on without it.
TEST_SECONDS = 150
pytestmark = pytest.mark.timeout(TEST_SECONDS, method="thread")
DEADLINE = [math.inf]                    # the running test's, less a margin: every inner wait ends before it (left)


@pytest.fixture(autouse=True)
def in_a_folder_of_its_own(tmp_path, monkeypatch):
    """Each test runs in its own working folder, where ViZDoom's _vizdoom/ lands, with its deadline set and no stop
    heard (as main starts each command), nor left for the next test's module fixtures."""
    monkeypatch.chdir(tmp_path)
    DEADLINE[0] = time.time() + TEST_SECONDS - 10
    msc.SIGNALS.first, msc.SIGNALS.at, msc.SIGNALS.written = None, 0.0, False
    yield
    msc.SIGNALS.first, msc.SIGNALS.at, msc.SIGNALS.written = None, 0.0, False


def left(seconds):
    """A wait of `seconds`, cut to end before the test's deadline: a test's inner timeouts never add up past it."""
    return max(1.0, min(seconds, DEADLINE[0] - time.time()))

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "scenarios"))
import make_battle  # noqa: E402


# ---------------------------------------------------------------------------
# A tiny environment (no ViZDoom): a bar in one of n columns; the action naming it earns 1
# ---------------------------------------------------------------------------
class CueEnv:
    """Each step shows a bright bar in one of the task's n action columns; choosing it earns 1 (after scaling)."""
    LENGTH = 8
    asked = answered = 0                        # no engine: never waiting for one (msc.watch_engines)

    def __init__(self, task, seed):
        self.task, self.n = task, msc.TASKS[task]["n_actions"]
        self.rng = np.random.default_rng(seed)
        self.win = 1.0 / msc.TASKS[task]["reward_scale"]   # the trainer scales it back to 1

    def _frame(self):
        self.cue = int(self.rng.integers(self.n))
        frame = np.zeros((msc.HEIGHT, msc.WIDTH), np.uint8)
        width = msc.WIDTH // self.n
        frame[:, self.cue * width:(self.cue + 1) * width] = 255
        return frame

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t, self.hits = 0, 0
        return self._frame()

    def step(self, action):
        reward = self.win if action == self.cue else 0.0
        self.hits += action == self.cue
        self.t += 1
        done = self.t >= self.LENGTH
        return reward, done, None if done else self._frame()

    def measures(self):
        return {m: float(self.hits) for m in msc.TASKS[self.task]["measures"]}

    def close(self):
        pass

    def kill(self):
        pass


def train(config, make_env=None, state=None):
    """A training of config (from a checkpoint's state) to its end, or its stop by a signal (which main turns into
    128 + n) -> its counters, and the training."""
    run = msc.Training(config, make_env, state)
    try:
        return run.learn(), run
    except msc.Exit as stop:
        if stop.args[0] is not None:              # an error: the test's to see
            raise
        return dict(run.counters), run


def tiny_config(tmp_path, *extra, name="run"):
    args = msc.parse_args(["--target", "c", "--subtasks", "s", "--threads", "4", "--steps", "200",
                           "--run-dir", str(tmp_path / name), "--lr-perception", "5e-3", "--lr-heads", "5e-3",
                           *extra])
    config = msc.make_config(args)
    os.makedirs(config["run_dir"])
    with open(os.path.join(config["run_dir"], "config.json"), "w") as f:
        json.dump(config, f)
    return config


def cli(*args, timeout=120, cwd=None):
    return subprocess.run([sys.executable, os.path.join(HERE, "msc_a3c.py"), *args], capture_output=True,
                          text=True, timeout=left(timeout), cwd=cwd)


# ---------------------------------------------------------------------------
# 3.1: eq. (1) and the loss of eq. (2)-(4)
# ---------------------------------------------------------------------------
def test_n_step_returns_bootstrapped_and_terminal():
    # R_2 = 2 + 0.5 * 10 = 7, R_1 = 0 + 0.5 * 7 = 3.5, R_0 = 1 + 0.5 * 3.5 = 2.75
    assert msc.n_step_returns([1.0, 0.0, 2.0], 10.0, gamma=0.5).tolist() == [2.75, 3.5, 7.0]
    # terminal: bootstrap 0; gamma 0.99 -> R_1 = -1, R_0 = 1 - 0.99
    assert np.allclose(msc.n_step_returns([1.0, -1.0], 0.0, gamma=0.99), [0.01, -1.0])


def test_a3c_loss_gradient_matches_hand_computation():
    # One step, two actions, logits (0, ln 3): pi = (1/4, 3/4); action 1; R = 2, V = 1.5.
    logits = torch.tensor([[0.0, math.log(3.0)]], requires_grad=True)
    value = torch.tensor([1.5], requires_grad=True)
    loss = msc.a3c_loss(logits, value, torch.tensor([1]), torch.tensor([2.0]), beta=0.01)
    loss.backward()
    p = [0.25, 0.75]
    H = -(p[0] * math.log(p[0]) + p[1] * math.log(p[1]))
    advantage = 2.0 - 1.5
    # d(-log pi_1 * A)/dz_j = (pi_j - [j == 1]) A ; dH/dz_j = -pi_j (log pi_j + H)
    expected = [(p[j] - (j == 1)) * advantage + 0.01 * p[j] * (math.log(p[j]) + H) for j in range(2)]
    assert np.allclose(logits.grad.numpy()[0], expected, atol=1e-6)
    # by hand: H = 0.56233, dz_0 = 0.25 x 0.5 + 0.01 x 0.25 x (ln 0.25 + H) = 0.125 - 0.00206
    assert np.allclose(logits.grad.numpy()[0], [0.12294, -0.12294], atol=1e-5)
    assert value.grad.item() == pytest.approx(1.5 - 2.0)        # eq. (4): d 0.5 (R - V)^2 / dV = V - R


def test_a3c_loss_sums_over_the_rollout():
    logits = torch.zeros(3, 2, requires_grad=True)
    values = torch.zeros(3, requires_grad=True)
    msc.a3c_loss(logits, values, torch.tensor([0, 0, 1]), torch.tensor([1.0, 2.0, 3.0]), beta=0.0).backward()
    assert values.grad.tolist() == [-1.0, -2.0, -3.0]
    assert np.allclose(logits.grad.numpy(), [[-0.5, 0.5], [-1.0, 1.0], [1.5, -1.5]])


# ---------------------------------------------------------------------------
# 3.4: shared RMSProp (eq. 5-6), annealing, LogUniform, thread split
# ---------------------------------------------------------------------------
def test_shared_rmsprop_two_steps_by_hand():
    theta = torch.tensor([1.0])
    opt = msc.SharedRMSProp(theta, alpha=0.99, eps=0.1)
    opt.step(torch.tensor([2.0]), lr=0.01)
    g1 = 0.01 * 4.0                                              # eq. (5) from g = 0
    t1 = 1.0 - 0.01 * 2.0 / math.sqrt(g1 + 0.1)                  # eq. (6), eps inside the root
    assert opt.g.item() == pytest.approx(g1)
    assert theta.item() == pytest.approx(t1)
    opt.step(torch.tensor([-1.0]), lr=0.01)
    g2 = 0.99 * g1 + 0.01 * 1.0
    assert opt.g.item() == pytest.approx(g2)
    assert theta.item() == pytest.approx(t1 + 0.01 / math.sqrt(g2 + 0.1))
    assert theta.item() == pytest.approx(0.972402, abs=1e-6)


def test_anneal_linear_to_final():
    assert msc.anneal(0, 1e-2, 0, 100) == pytest.approx(1e-2)
    assert msc.anneal(50, 1e-2, 0, 100) == pytest.approx(0.00505)
    assert msc.anneal(100, 1e-2, 0, 100) == pytest.approx(1e-4)
    assert msc.anneal(250, 1e-2, 0, 100) == pytest.approx(1e-4)
    assert msc.anneal(30, 3e-4, 0, 60, final=1e-4) == pytest.approx(2e-4)
    # from 5e-4 at counter 100 to 1e-4 at 300: a quarter of the way at 150
    assert msc.anneal(150, 5e-4, 100, 300) == pytest.approx(4e-4) and msc.anneal(50, 5e-4, 100, 300) == 5e-4
    assert msc.anneal(5, 1e-2, 0, 0) == pytest.approx(1e-4)         # nothing to anneal over (a Threshold of 0)


def test_log_uniform_rates():
    rng = np.random.default_rng(0)
    draws = np.array([msc.log_uniform(rng) for _ in range(4000)])
    assert draws.min() >= 1e-4 and draws.max() <= 1e-2
    logs = np.log10(draws)                                       # uniform on [-4, -2]: mean -3, sd 2/sqrt(12)
    assert abs(logs.mean() + 3) < 0.03 and abs(logs.std() - 2 / math.sqrt(12)) < 0.03


def test_default_rates_are_fixed_and_lr_sample_draws_the_papers(tmp_path):
    base = ["--target", "cn", "--subtasks", "c", "--seed", "7"]
    config = msc.make_config(msc.parse_args(base))
    assert config["lr_perception"] == 1e-3 and config["lr_heads"] == {"cn": 1e-2, "c": 1e-2}
    sampled = msc.make_config(msc.parse_args(base + ["--lr-sample"]))
    rng = np.random.default_rng(7)                   # eta^p first, then each head in task order
    draws = [10 ** rng.uniform(-4, -2) for _ in range(3)]
    assert [sampled["lr_perception"], sampled["lr_heads"]["cn"], sampled["lr_heads"]["c"]] == pytest.approx(draws)
    assert config["medkit_bonus"] == {"cn": 100, "c": 100}
    assert msc.make_config(msc.parse_args(base + ["--map-rewards"]))["medkit_bonus"] == {"cn": 0, "c": 0}


def test_preprocess_averages_each_3x4_block():
    screen = np.zeros((120, 160), np.uint8)
    screen[0:3, 0:4] = np.arange(12).reshape(3, 4)   # mean 5.5, floored
    screen[3:6, 4:8] = 255
    screen[119, 159] = 240                           # one bright pixel of its block: 240 / 12
    frame = msc.preprocess(screen)
    assert frame.shape == (40, 40) and frame.dtype == np.uint8
    assert frame[0, 0] == 5 and frame[1, 1] == 255 and frame[39, 39] == 20
    assert int(frame.astype(int).sum()) == 5 + 255 + 20


def test_initial_weights_are_orthogonal_with_zero_biases():
    torch.manual_seed(3)
    net = msc.MasterSlaveNet({"c": 3, "s": 6})
    for conv in convs_of(net):                       # 32 rows of 36 or 288 inputs: orthonormal rows, gain sqrt 2
        w = conv.weight.detach().flatten(1)
        assert torch.allclose(w @ w.T, 2 * torch.eye(32), atol=1e-4) and not conv.bias.any()
    for weight in (net.lstm.weight_ih_l0, net.lstm.weight_hh_l0):
        for gate in weight.detach().split(msc.LSTM_SIZE):
            assert torch.allclose(gate @ gate.T, torch.eye(msc.LSTM_SIZE), atol=1e-4)
    assert not net.lstm.bias_ih_l0.any() and not net.lstm.bias_hh_l0.any()
    for n, head in (("c", net.heads["c"]), ("s", net.heads["s"])):
        w = head.weight.detach()
        assert torch.allclose(w[:-1] @ w[:-1].T, 1e-4 * torch.eye(msc.TASKS[n]["n_actions"]), atol=1e-8)
        assert float(w[-1].norm()) == pytest.approx(1.0, abs=1e-5) and not head.bias.any()


def test_cnn_sees_each_frame_after_its_brightness_and_contrast_are_removed():
    torch.manual_seed(0)
    net = msc.MasterSlaveNet({"s": 6})
    frames = torch.randint(0, 100, (2, msc.FRAME_STACK, msc.HEIGHT, msc.WIDTH))
    brighter = frames * 2 + 40                       # each frame x -> 2x + 40, still within 0..255
    with torch.no_grad():
        a, b = (net.cnn(msc.standardise(x.to(torch.uint8))) for x in (frames, brighter))
    assert torch.allclose(a, b, atol=1e-5) and a.std() > 0.05
    flat = torch.full((1, msc.FRAME_STACK, msc.HEIGHT, msc.WIDTH), 77, dtype=torch.uint8)
    with torch.no_grad():                            # a flat frame becomes all zeros: the network's biases only
        assert torch.allclose(net.cnn(msc.standardise(flat)), net.cnn(msc.standardise(torch.zeros_like(flat))))


def test_assign_threads_and_thresholds():
    threads = msc.assign_threads("battle", ["c", "cn", "s"], 16)
    assert len(threads) == 16
    assert [threads.count(t) for t in ("battle", "c", "cn", "s")] == [8, 3, 3, 2]
    assert msc.assign_threads("cn", [], 4) == ["cn"] * 4
    assert sorted(msc.assign_threads("cn", ["c"], 3)) == ["c", "cn", "cn"]
    assert [msc.assign_threads("battle", ["c", "cn", "s"], 4).count(t) for t in ("battle", "c", "cn", "s")] == [1, 1, 1, 1]
    assert msc.thresholds("battle", threads, 1000) == {"battle": 1000, "c": 375, "cn": 375, "s": 250}



def test_rollout_slots_hold_back_the_rest_and_serve_in_arrival_order():
    slots = msc.RolloutSlots(1)
    order, threads = [], []
    slots.__enter__()                                            # this thread holds the only slot

    def rollout(name):
        with slots:
            order.append(name)

    for name in ("first", "second", "third"):
        threads.append(threading.Thread(target=rollout, args=(name,)))
        threads[-1].start()
        deadline = time.time() + 10
        while len(slots.waiting) < len(threads) and time.time() < deadline:   # queued in this order
            time.sleep(0.001)
        assert len(slots.waiting) == len(threads)
    time.sleep(0.05)
    assert order == []                                           # nobody runs while the slot is taken
    slots.__exit__(None, None, None)
    for t in threads:
        t.join(5)
    assert order == ["first", "second", "third"] and slots.free == [0]


def test_rollout_slots_never_exceed_their_number():
    slots, lock = msc.RolloutSlots(3), threading.Lock()
    inside, peak = [0], [0]

    held, clashes = set(), []

    def rollouts():
        for _ in range(20):
            with slots as slot:
                with lock:
                    inside[0] += 1
                    peak[0] = max(peak[0], inside[0])
                    clashes.extend([slot] if slot in held else [])   # a slot's copy of theta' is one thread's
                    held.add(slot)
                time.sleep(0.001)
                with lock:
                    inside[0] -= 1
                    held.discard(slot)

    threads = [threading.Thread(target=rollouts) for _ in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert peak[0] == 3 and inside[0] == 0 and sorted(slots.free) == [0, 1, 2] and clashes == []



def test_a_forfeited_slot_is_replaced_and_never_handed_back():
    slots, inside, leave = msc.RolloutSlots(1), threading.Event(), threading.Event()

    def stalled_rollout():                           # holds slot 0 until told to leave, as a woken thread would
        with slots:
            inside.set()
            leave.wait(10)

    stalled = threading.Thread(target=stalled_rollout)
    stalled.start()
    assert inside.wait(10)
    assert slots.forfeit(stalled.ident) and not slots.forfeit(stalled.ident)   # once, and only a held one
    slots.add(1)                                     # watch_engines' new slot, with a new copy of theta'
    with slots as slot:
        assert slot == 1
    leave.set()
    stalled.join(10)
    assert slots.free == [1] and slots.held == {}    # one slot, as at the start

def convs_of(net):
    return [m for m in net.cnn if isinstance(m, torch.nn.Conv2d)]


def test_acting_through_the_lstm_cell_equals_the_rollout_through_nn_lstm():
    torch.manual_seed(0)
    net = msc.MasterSlaveNet({"s": 6})
    frames = torch.randint(0, 256, (7, msc.FRAME_STACK, msc.HEIGHT, msc.WIDTH), dtype=torch.uint8)
    state = (torch.randn(1, msc.LSTM_SIZE), torch.randn(1, msc.LSTM_SIZE))
    steps, hc = [], state
    with torch.no_grad():
        for t in range(7):                           # one acting step at a time: act's LSTM cell
            hc = net.act(frames[t:t + 1], hc, "s", torch.Generator())[1]
            steps.append(net.heads["s"](hc[0]))
        logits, values, (h, c) = net(frames, state, "s")
    steps = torch.cat(steps)
    assert logits.shape == (7, 6) and values.shape == (7,) and h.shape == c.shape == (1, msc.LSTM_SIZE)
    assert torch.allclose(steps[:, :-1], logits, atol=1e-5) and torch.allclose(steps[:, -1], values, atol=1e-5)
    assert torch.allclose(hc[0], h, atol=1e-5) and torch.allclose(hc[1], c, atol=1e-5)


def same_weights(local, sizes):
    """A plain MasterSlaveNet holding the weights of a rollout slot's copy."""
    plain = msc.MasterSlaveNet(sizes)
    for name, flat in msc.parameter_groups(plain).items():
        flat.copy_(local.flat[name])
    return plain


def test_compiled_net_is_torchscript_here_and_equals_the_plain_module_bit_for_bit():
    assert msc.torchscript_compiles() and msc.compiled_path() == "acting: TorchScript"
    torch.manual_seed(0)
    local = msc.local_network(["c", "s"])                        # a rollout slot's copy, as training makes it
    plain = same_weights(local, {"c": 3, "s": 6})
    assert isinstance(local.net, msc.CompiledNet) and type(plain) is msc.MasterSlaveNet
    frames = torch.randint(0, 256, (21, msc.FRAME_STACK, msc.HEIGHT, msc.WIDTH), dtype=torch.uint8)
    state = (torch.randn(1, msc.LSTM_SIZE), torch.randn(1, msc.LSTM_SIZE))
    for task in ("c", "s"):
        for _ in range(3):                           # TorchScript profiles its first calls, then optimises
            outputs = []
            for net in (local.net, plain):           # the rollout's outputs, state and gradient
                logits, values, (h, c) = net(frames, state, task)
                params = net.perception() + list(net.heads[task].parameters())
                grads = torch.autograd.grad(logits.pow(2).sum() + values.pow(2).sum(), params)
                outputs.append([logits, values, h, c, *grads])
            assert all(torch.equal(x, y) for x, y in zip(*outputs)) and len(outputs[0]) == 4 + 14
        with torch.no_grad():
            for trial in range(20):                  # acting: the same action and state
                a1, (h1, c1) = local.net.act(frames[trial:trial + 1], state, task, torch.Generator().manual_seed(trial))
                a2, (h2, c2) = plain.act(frames[trial:trial + 1], state, task, torch.Generator().manual_seed(trial))
                assert a1 == a2 and torch.equal(h1, h2) and torch.equal(c1, c2)
    assert isinstance(msc.POOL_SCREEN, torch.jit.ScriptFunction)
    screen = torch.randint(0, 256, (120, 160), dtype=torch.uint8)         # ViZDoom's 160x120 grey screen
    assert torch.equal(msc.POOL_SCREEN(screen), msc.pool_screen(screen))


@pytest.mark.parametrize("compiled", [True, False])
def test_act_samples_actions_with_the_policys_probabilities(compiled):
    local = msc.local_network(["s"])
    probs = torch.tensor([0.05, 0.1, 0.15, 0.2, 0.0, 0.5])
    with torch.no_grad():
        local.flat["s"].zero_()                      # the head: weights 0, the policy's biases logits of probs
        local.flat["s"][-7:-1] = torch.log(probs.clamp(min=1e-30))
        net = local.net if compiled else same_weights(local, {"s": 6})
        frames = torch.randint(0, 256, (1, msc.FRAME_STACK, msc.HEIGHT, msc.WIDTH), dtype=torch.uint8)
        generator = torch.Generator().manual_seed(5)
        counts = np.bincount([net.act(frames, msc.zero_state(), "s", generator)[0] for _ in range(2000)], minlength=6)
    # binomial standard error at p = 0.5 and 2000 draws is 0.0112; 4 of them
    assert counts[4] == 0 and np.abs(counts / 2000 - probs.numpy()).max() < 0.045, counts


def test_without_torchscript_the_plain_module_trains(tmp_path, monkeypatch):
    def no_torchscript(fn):
        raise RuntimeError("no TorchScript in this build")
    monkeypatch.setattr(torch.jit, "script", no_torchscript)
    msc.torchscript_compiles.cache_clear()
    try:
        assert msc.compiled(msc.pool_screen) is msc.pool_screen
        assert msc.compiled_path().startswith("acting: eager")
        config = tiny_config(tmp_path, "--steps", "500")
        counters, run = train(config, make_env=CueEnv)
        assert all(type(local.net) is msc.MasterSlaveNet for local in run.local) and counters["s"] > 500
    finally:
        monkeypatch.undo()
        msc.torchscript_compiles.cache_clear()


def test_flat_groups_are_the_parameters():
    net = msc.MasterSlaveNet({"c": 3, "s": 6})
    groups = msc.parameter_groups(net)
    assert set(groups) == {"perception", "c", "s"}
    assert groups["c"].numel() == 257 * 4 and groups["s"].numel() == 257 * 7
    groups["perception"].zero_()
    assert all(float(p.detach().abs().sum()) == 0 for p in net.perception())


# ---------------------------------------------------------------------------
# Algorithm 1: one rollout of actor_learner against an independent computation
# ---------------------------------------------------------------------------
class RolloutGame:
    """A scripted game: fixed frames and raw rewards, `length` steps to a terminal state (None: never); it
    records the actions taken and sets run.stop at step `stop_at`, so actor_learner makes exactly one update."""
    asked = answered = 0

    def __init__(self, run, rewards, length, stop_at, seed=0):
        self.run, self.rewards, self.length, self.stop_at = run, rewards, length, stop_at
        rng = np.random.default_rng(seed)
        self.screens = rng.integers(0, 256, (len(rewards) + 2, msc.HEIGHT, msc.WIDTH), dtype=np.uint8)
        self.t, self.actions = 0, []

    def reset(self, seed=None):
        self.t = 0
        return self.screens[0]

    def step(self, action):
        self.actions.append(int(action))
        reward = self.rewards[self.t]
        self.t += 1
        if self.t == self.stop_at:
            self.run.stop.set()
        done = self.length is not None and self.t >= self.length
        return reward, done, None if done else self.screens[self.t]

    def measures(self):
        return {}


def by_hand_forward(p, stacks, h, c, task):
    """Figure 2 written out with torch primitives: standardise each frame, four conv + ELU, LSTM gates, head
    -> logits, values and the LSTM state (h, c) after each stack."""
    outputs, states = [], []
    for stack in stacks:
        x = stack.double().reshape(msc.FRAME_STACK, -1)
        x = x - x.mean(1, keepdim=True)
        x = x / (x.pow(2).sum(1, keepdim=True) / (x.shape[1] - 1)).sqrt().clamp(min=1.0)
        x = x.reshape(1, msc.FRAME_STACK, msc.HEIGHT, msc.WIDTH)
        for w, b in p["convs"]:
            x = F.elu(F.conv2d(x, w, b, stride=2, padding=1))
        gates = x.reshape(1, -1) @ p["w_ih"].T + p["b_ih"] + h @ p["w_hh"].T + p["b_hh"]
        i, f, g, o = gates.chunk(4, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        w, b = p["heads"][task]
        outputs.append(h @ w.T + b)
        states.append((h.detach(), c.detach()))
    out = torch.cat(outputs)
    return out[:, :-1], out[:, -1], states


def stacks_of(screens):
    """The stacks of four frames an episode's screens make: the first repeated, then one shifted in a step."""
    stack, stacks = torch.from_numpy(np.repeat(screens[:1], msc.FRAME_STACK, 0)), []
    for t in range(len(screens)):
        stacks.append(stack)
        stack = torch.cat([stack[1:], torch.from_numpy(screens[t + 1:t + 2])])
    return stacks


def by_hand_rollout(before, g_before, stacks, state, raw, actions, replay, bootstrapped, eta_p, eta_s):
    """One rollout of Shoot's head by hand, in float64, from the shared theta `before` (theta' = theta) and the
    LSTM state at t_start: asserts the actions replay from `replay`, returns (theta and g expected after the
    update, the norm before the clip, the acting LSTM state after the last step)."""
    n = len(raw)
    def leaf(x):                                           # in float64: the code's float32 rounding shows
        return x.double().requires_grad_()
    leaves = {"convs": [(leaf(w), leaf(b)) for w, b in before["convs"]],
              **{k: leaf(before[k]) for k in ("w_ih", "w_hh", "b_ih", "b_hh")},
              "heads": {"s": tuple(leaf(x) for x in before["heads"]["s"])}}
    logits, values, states = by_hand_forward(leaves, stacks[:n + bootstrapped], *state, "s")
    assert actions == [int(torch.multinomial(F.softmax(logits[t:t + 1].detach().float(), 1), 1, generator=replay))
                       for t in range(n)]                  # a_t ~ pi(. | s_t), one draw a step
    R = float(values[n].detach()) if bootstrapped else 0.0          # V(s_t) of the state after the rollout, or 0
    returns = []
    for r in reversed(raw):
        R = 0.01 * r + 0.99 * R                            # Shoot's reward scale 0.01, gamma 0.99
        returns.insert(0, R)
    returns = torch.tensor(returns, dtype=torch.float64)
    log_pi = F.log_softmax(logits[:n], 1)
    advantage = (returns - values[:n]).detach()
    entropy = -(log_pi.exp() * log_pi).sum(1)
    loss = (-(log_pi[torch.arange(n), torch.tensor(actions)] * advantage) - 0.01 * entropy
            + 0.5 * (returns - values[:n]) ** 2).sum()
    perception = [x for wb in leaves["convs"] for x in wb] + [leaves[k] for k in ("w_ih", "w_hh", "b_ih", "b_hh")]
    grads = torch.autograd.grad(loss, perception + list(leaves["heads"]["s"]))
    norm = float(torch.sqrt(sum((g ** 2).sum() for g in grads)))
    grads = [g * min(1.0, 40.0 / norm) for g in grads]

    def rmsprop(theta, g, d, eta):                         # eq. (5), then eq. (6)
        g = 0.99 * g.double() + 0.01 * d * d
        return theta.double() - eta * d / torch.sqrt(g + 0.1), g

    old = perception_pieces(before)
    g_p = split_like(g_before["perception"], old)
    g_s = split_like(g_before["s"], before["heads"]["s"])
    expected = [rmsprop(theta, g, d, eta_p) for theta, g, d in zip(old, g_p, grads[:len(old)])]
    expected += [rmsprop(theta, g, d, eta_s) for theta, g, d in zip(before["heads"]["s"], g_s, grads[len(old):])]
    return expected, norm, states[n - 1]


def assert_update(before, after, g_before, g_after, expected):
    """The shared theta and RMSProp g after an update of Shoot's head are `expected` (g below: to 1e-3 relative,
    as torch's float32 norm of 400k elements is off by about 5e-5, and d^2 doubles it); the other head untouched."""
    old, new = perception_pieces(before) + list(before["heads"]["s"]), perception_pieces(after) + list(after["heads"]["s"])
    g_new = split_like(g_after["perception"], perception_pieces(before)) + split_like(g_after["s"], before["heads"]["s"])
    for theta, theta_new, g, (expected_theta, expected_g) in zip(old, new, g_new, expected):
        assert torch.allclose(theta_new.double(), expected_theta, atol=1e-6, rtol=0)
        assert torch.allclose(g.double(), expected_g, rtol=1e-3, atol=1e-8)
        assert not torch.equal(theta_new, theta)           # the update landed in the shared theta
    for theta, theta_new in zip(before["heads"]["c"], after["heads"]["c"]):   # the other head: untouched
        assert torch.equal(theta, theta_new)
    assert torch.equal(g_after["c"], g_before["c"])


def one_rollout_run(tmp_path):
    """c master, s slave; T at 1,500 of 8,000 (perception's schedule), T_s at 300 of 3,000; RMSProp's g as a long
    run leaves it, not zero; every slot's theta' stale, so that a rollout must synchronise it."""
    config = tiny_config(tmp_path, "--lr-perception", "2e-3", "--lr-heads", "5e-3")
    config["thresholds"] = {"c": 5000, "s": 3000}
    run = msc.Training(config)
    run.counters.update(T=1500, c=1200, s=300)
    torch.manual_seed(7)
    for opt in run.optimizers.values():
        opt.g.uniform_(0.0, 0.05)
    for local in run.local:
        for param in local.net.parameters():
            param.data.normal_()
    return run


def rates(T, T_s):
    """eta^p annealed with T over all thresholds (8,000), eta_s^d with T_s over Threshold_s (3,000)."""
    return 2e-3 + (1e-4 - 2e-3) * T / 8000, 5e-3 + (1e-4 - 5e-3) * T_s / 3000


@pytest.mark.parametrize("case", ["t_max, bootstrapped, clipped", "terminal, unclipped"])
def test_one_rollout_of_actor_learner_is_algorithm_1(tmp_path, case):
    bootstrapped = case.startswith("t_max")
    n = msc.T_MAX if bootstrapped else 7
    raw = [20.0 * (-1) ** k + 5 * k for k in range(n)] if bootstrapped else [float(k % 3) for k in range(n)]
    run = one_rollout_run(tmp_path)
    game = RolloutGame(run, raw, None if bootstrapped else n, stop_at=n)
    before = shared_pieces(run)
    g_before = {k: o.g.clone() for k, o in run.optimizers.items()}
    msc.actor_learner(run, 1, "s", game, torch.Generator().manual_seed(11))
    zeros = torch.zeros(1, msc.LSTM_SIZE, dtype=torch.float64)
    expected, norm, _ = by_hand_rollout(before, g_before, stacks_of(game.screens), (zeros, zeros), raw,
                                        game.actions, torch.Generator().manual_seed(11), bootstrapped,
                                        *rates(1500 + n, 300 + n))
    assert (norm > 40) == bootstrapped, norm               # case A clips, case B does not
    assert_update(before, shared_pieces(run), g_before, {k: o.g for k, o in run.optimizers.items()}, expected)
    assert run.counters == {"T": 1500 + n, "c": 1200, "s": 300 + n}        # T and T_s advanced by n, T_c not


class EpisodesGame:
    """A scripted game of episodes of `length` steps, each on screens of its own; it records the actions, and
    snapshots of the shared theta and g are taken at each update (just before the perception step)."""
    asked = answered = 0

    def __init__(self, run, length, stop_at):
        self.run, self.length, self.stop_at = run, length, stop_at
        self.rng = np.random.default_rng(3)
        self.episodes, self.actions, self.k = [], [], 0

    def reset(self, seed=None):
        self.episodes.append(self.rng.integers(0, 256, (self.length + 1, msc.HEIGHT, msc.WIDTH), dtype=np.uint8))
        self.t = 0
        return self.episodes[-1][0]

    def reward(self, k):
        return 20.0 * (-1) ** k + 3 * (k % 7)

    def step(self, action):
        self.actions.append(int(action))
        reward = self.reward(self.k)
        self.k, self.t = self.k + 1, self.t + 1
        if self.k == self.stop_at:
            self.run.stop.set()
        done = self.t >= self.length
        return reward, done, None if done else self.episodes[-1][self.t]

    def measures(self):
        return {}


def test_two_rollouts_of_one_episode_then_the_next_episode_are_algorithm_1(tmp_path):
    # An episode of 25 steps: a t_max rollout, then 5 steps to its terminal state (the LSTM state and the frames
    # carried over from the first), then a new episode (the LSTM state zero, its first frame repeated), stopped
    # after 4 steps (bootstrapped from V(s_t)).
    run = one_rollout_run(tmp_path)
    game = EpisodesGame(run, 25, stop_at=29)
    snapshots, real_step = [], run.optimizers["perception"].step

    def snapshot_then_step(d, lr):
        snapshots.append((shared_pieces(run), {k: o.g.clone() for k, o in run.optimizers.items()}))
        real_step(d, lr)

    run.optimizers["perception"].step = snapshot_then_step
    msc.actor_learner(run, 1, "s", game, torch.Generator().manual_seed(11))
    snapshots.append((shared_pieces(run), {k: o.g.clone() for k, o in run.optimizers.items()}))
    assert len(snapshots) == 4 and len(game.episodes) == 2 and len(game.actions) == 29
    first, second = stacks_of(game.episodes[0]), stacks_of(game.episodes[1])
    zeros = torch.zeros(1, msc.LSTM_SIZE, dtype=torch.float64)
    replay = torch.Generator().manual_seed(11)
    rollouts = [(first[:21], 0, 20, True), (first[20:25], 20, 25, False), (second[:5], 25, 29, True)]
    state, T = (zeros, zeros), 1500
    for k, (stacks, start, end, bootstrapped) in enumerate(rollouts):
        if k == 2:
            state = (zeros, zeros)                          # a new episode: the LSTM state from zero
        T += end - start
        expected, _, state = by_hand_rollout(*snapshots[k], stacks, state, [game.reward(i) for i in range(start, end)],
                                             game.actions[start:end], replay, bootstrapped, *rates(T, T - 1200))
        assert_update(snapshots[k][0], snapshots[k + 1][0], snapshots[k][1], snapshots[k + 1][1], expected)
    assert run.counters == {"T": 1529, "c": 1200, "s": 329}


def split_like(flat, tensors):
    """A flat vector cut into the shapes of `tensors`, in order."""
    return [x.view_as(t) for x, t in zip(flat.split([t.numel() for t in tensors]), tensors)]


def shared_pieces(run):
    """The shared theta by role (a copy): convs [(w, b)] x 4, the LSTM's four tensors, each head's (w, b)."""
    net = msc.MasterSlaveNet({t: msc.TASKS[t]["n_actions"] for t in run.config["tasks"]})
    for name, flat in msc.parameter_groups(net).items():
        flat.copy_(run.shared[name])
    lstm = {k: getattr(net.lstm, name).detach().clone() for k, name in
            (("w_ih", "weight_ih_l0"), ("w_hh", "weight_hh_l0"), ("b_ih", "bias_ih_l0"), ("b_hh", "bias_hh_l0"))}
    return {"convs": [(c.weight.detach().clone(), c.bias.detach().clone()) for c in convs_of(net)], **lstm,
            "heads": {t: (h.weight.detach().clone(), h.bias.detach().clone()) for t, h in net.heads.items()}}


def perception_pieces(pieces):
    """theta^p of shared_pieces as a list: each conv's weight and bias, then the LSTM's four tensors."""
    return [x for wb in pieces["convs"] for x in wb] + [pieces[k] for k in ("w_ih", "w_hh", "b_ih", "b_hh")]


# ---------------------------------------------------------------------------
# Learning: a short multi-thread run beats the random policy on the tiny environment
# ---------------------------------------------------------------------------
def test_master_slave_run_learns_the_cue_task(tmp_path):
    config = tiny_config(tmp_path, "--steps", "2000")
    counters, _ = train(config, make_env=CueEnv)
    assert counters["c"] > 2000 and counters["s"] > 2000
    assert counters["T"] == counters["c"] + counters["s"]
    state = msc.Training.load(os.path.join(config["run_dir"], "checkpoint.pt"))
    rewards = [r["reward"] * 0.01 for r in msc.evaluate(state, 50, seed=123, make_env=CueEnv)]
    random_policy = CueEnv.LENGTH / 3
    assert np.mean(rewards) > 2 * random_policy, np.mean(rewards)


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="Linux scheduling policy")
def test_batch_scheduling_covers_the_worker_and_what_it_starts_not_the_main_thread():
    seen = {}

    def worker():
        msc.batch_scheduling()
        child = subprocess.Popen(["sleep", "5"])              # as a game's engine is started
        seen["thread"], seen["child"] = os.sched_getscheduler(0), os.sched_getscheduler(child.pid)
        child.kill()
        child.wait(10)

    t = threading.Thread(target=worker)
    t.start()
    t.join(10)
    assert seen == {"thread": os.SCHED_BATCH, "child": os.SCHED_BATCH}
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@pytest.fixture
def signals_handled():
    """Ctrl-C and SIGTERM handled in this process as main handles them on the command line (msc.on_signal)."""
    before = {s: signal.signal(s, msc.on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in before.items():
        signal.signal(s, handler)


def test_more_threads_than_rollout_slots_take_turns_and_stop_on_ctrl_c(tmp_path, monkeypatch, signals_handled):
    monkeypatch.setattr(msc, "CORES", 1)                          # 1 + 1 = 2 slots for 8 threads
    monkeypatch.setattr(msc, "ROLLOUT_SLOTS_OVER_CORES", 1)
    config = tiny_config(tmp_path, "--threads", "8", "--steps", "1000")
    counters, run = train(config, make_env=CueEnv)
    assert sorted(run.slots.free) == [0, 1] and counters["c"] > 1000 and counters["s"] > 1000
    with open(os.path.join(config["run_dir"], "episodes.csv")) as f:
        per_thread = np.bincount([int(row["thread"]) for row in csv.DictReader(f)], minlength=8)
    # one CueEnv episode per turn: served in arrival order, every thread gets about the same number (about 31;
    # the other test worker's load can delay a thread's return to the queue: 29 to 34 seen once in CI)
    assert per_thread.min() > 0 and per_thread.max() - per_thread.min() <= 6, per_thread

    config = tiny_config(tmp_path, "--threads", "8", "--steps", "1000000000", name="stopped")
    sent, lock = [], threading.Lock()

    class CtrlC(CueEnv):
        def step(self, action):
            with lock:                                   # once, from a worker: the run and its handler are in
                if not sent and self.t == 5:
                    sent.append(time.time())
                    os.kill(os.getpid(), signal.SIGINT)
            return super().step(action)

    run = msc.Training(config, CtrlC)
    with pytest.raises(msc.Exit) as stop:                # the status main returns: 128 + SIGINT
        run.learn()
    counters = run.counters
    assert stop.value.args == (None, 130) and msc.SIGNALS.first == signal.SIGINT and time.time() - sent[0] < 10
    assert msc.Training.load(os.path.join(config["run_dir"], "checkpoint.pt"))["counters"]["T"] == counters["T"]


# ---------------------------------------------------------------------------
# Command line: bad input exits 2 with one line, before any work
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A tiny trained run (c with s, CueEnv), shared by the tests that only read it: its folder."""
    config = tiny_config(tmp_path_factory.mktemp("small"))
    train(config, make_env=CueEnv)
    return config["run_dir"]


def copy_of(run_dir, tmp_path, name="copy"):
    """A copy of a run folder, for a test that resumes, locks or damages it."""
    return str(shutil.copytree(run_dir, tmp_path / name))


def unreadable_config(run_dir):
    """The run folder with half its config.json, as a disk that filled up might leave it -> the folder."""
    with open(os.path.join(run_dir, "config.json"), "r+") as f:
        f.truncate(len(f.read()) // 2)
    return run_dir


def checkpoint_with(small_run, path, config=None, params=None):
    """The small run's checkpoint with its config and params changed (merged), saved at `path` -> path."""
    state = torch.load(os.path.join(small_run, "checkpoint.pt"), weights_only=True)
    state["config"].update(config or {})
    state["params"].update(params or {})
    torch.save(state, path)
    return str(path)


def plot_folder(path, config, rows):
    """A run folder for --plot: its config.json and an episodes.csv of (task, T_i, reward) rows -> its path."""
    path.mkdir()
    (path / "config.json").write_text(json.dumps(config))
    with open(path / "episodes.csv", "w") as f:
        f.write(",".join(msc.CSV_FIELDS) + "\n")
        for task, T_i, reward in rows:
            f.write(f"0,{task},0,{T_i},{T_i},{reward},8,,,,\n")
    return str(path)


def two_definitions(tmp_path):
    """Two checkpoints that define task 'mine' (Shoot's cfg) with different reward scales."""
    shoot = os.path.join(HERE, "scenarios", "s.cfg")
    paths = []
    for scale in (0.01, 0.02):
        definition = msc.define_task("mine", shoot, scale)
        del msc.TASKS["mine"]
        config = {"target": "mine", "tasks": ["mine"], "task_defs": {"mine": definition}}
        torch.save({"config": config, "params": {"perception": torch.zeros(1), "mine": torch.zeros(1)}},
                   tmp_path / f"mine{scale}.pt")
        paths.append(str(tmp_path / f"mine{scale}.pt"))
    return paths


S_CONFIG = {"target": "s", "subtasks": [], "tasks": ["s"], "seed": 1}
BAD_INPUT = {   # case -> (argv, made from the test's folder, the small run and monkeypatch; the words said)
    "unknown target": (lambda d, r, m: ["--target", "duel"], "unknown target task 'duel'"),
    "unknown subtask": (lambda d, r, m: ["--subtasks", "c,x"], "unknown subtask 'x'"),
    "target as subtask": (lambda d, r, m: ["--target", "c", "--subtasks", "c,s"], "cannot also be a subtask"),
    "repeated subtask": (lambda d, r, m: ["--subtasks", "c,c"], "repeated"),
    "too few threads": (lambda d, r, m: ["--threads", "3"], "fewer than the 4 tasks"),
    "too few threads, 3 tasks": (lambda d, r, m: ["--target", "cn", "--subtasks", "battle,s", "--threads", "2"],
                                 "fewer than the 3 tasks"),
    "steps 0": (lambda d, r, m: ["--steps", "0"], "positive integer"),
    "steps text": (lambda d, r, m: ["--steps", "ten"], "positive integer"),
    "negative rate": (lambda d, r, m: ["--lr-heads", "-1"], "positive number"),
    "negative seed": (lambda d, r, m: ["--seed", "-1"], "integer >= 0"),
    "no checkpoint": (lambda d, r, m: ["--eval", "no/such/checkpoint.pt"], "checkpoint not found"),
    "no run to resume": (lambda d, r, m: ["--resume", "no/such/run"], "checkpoint not found"),
    "two commands": (lambda d, r, m: ["--eval", "a.pt", "--benchmark", "3"], "separate commands"),
    "record without eval": (lambda d, r, m: ["--record", "x.webp"], "one checkpoint"),
    "record of two": (lambda d, r, m: ["--eval", "a.pt", "b.pt", "--record", "x.webp"], "one checkpoint"),
    "record not webp": (lambda d, r, m: ["--eval", "a.pt", "--record", "x.gif"], "FILE.webp"),
    "record in no folder": (lambda d, r, m: ["--eval", "a.pt", "--record", "/proc/nope/x.webp"],
                            "its folder is not a folder this process can write in"),

    "run folder in /proc": (lambda d, r, m: ["--target", "s", "--subtasks", "none", "--run-dir", "/proc/x"],
                            "run folder /proc/x cannot be made"),
    "run folder is a file": (lambda d, r, m: (d / "afile").write_text("mine") and ["--target", "s", "--subtasks",
                                                                                 "none", "--run-dir", str(d / "afile")],
                             "afile exists; choose another --run-dir"),
    "run folder under a file": (lambda d, r, m: ["--target", "s", "--subtasks", "none", "--run-dir", "/dev/null/run"],
                                "cannot be made (Not a directory)"),
    "task with eval": (lambda d, r, m: ["--task", "d=x.cfg", "--eval", "x.pt"], "runs' own definitions"),
    "task named twice": (lambda d, r, m: ["--task", f"d={HERE}/scenarios/s.cfg", "--task", f"d={HERE}/scenarios/s.cfg",
                                          "--target", "d"], "another --task"),
    "checkpoint lacks a head": (lambda d, r, m: ["--eval", checkpoint_with(r, d / "x.pt", config={"tasks": ["c", "s", "cn"]})],
                                "(ValueError: it lacks ['cn'])"),
    "task neither built in nor defined": (lambda d, r, m: ["--eval", checkpoint_with(
        r, d / "x.pt", config={"tasks": ["c", "zz"]}, params={"zz": torch.zeros(1)})], "tasks ['zz'] are neither built in"),
    "task defined twice": (lambda d, r, m: ["--eval", *two_definitions(d)], "task 'mine' is defined twice, differently"),
    "different targets": (lambda d, r, m: ["--eval", os.path.join(r, "checkpoint.pt"),
                                           checkpoint_with(r, d / "x.pt", config={"target": "s"})],
                          "--eval checkpoints play different targets (c, s)"),
    "eval table exists": (lambda d, r, m: ["--eval", os.path.join(r, "checkpoint.pt"), "--out", str(r) + "/config.json"],
                          "config.json exists; choose another --out for the evaluation table"),
    "plot without out": (lambda d, r, m: ["--plot", r], "--plot needs --out FILE.png"),
    "plot without matplotlib": (lambda d, r, m: m.setitem(sys.modules, "matplotlib", None)
                                or ["--plot", r, "--out", "x.png"], "--plot needs matplotlib: pip install matplotlib"),
    "tensorboard with eval": (lambda d, r, m: ["--eval", "x.pt", "--tensorboard"],
                              "--tensorboard goes with a training run or --resume"),
    "plot of no folder": (lambda d, r, m: ["--plot", "no/such/run", "--out", "x.png"], "not found"),
    "plot out exists": (lambda d, r, m: ["--plot", r, "--out", os.path.join(r, "config.json")],
                        "config.json exists; choose another --out for the plot"),
    "plot of no episodes": (lambda d, r, m: ["--plot", plot_folder(d / "empty", S_CONFIG, []), "--out", "x.png"],
                            "no finished episodes in those runs to plot"),
    "plot seeds apart": (lambda d, r, m: ["--plot", plot_folder(d / "a", S_CONFIG, [("s", 10, 1), ("s", 20, 2)]),
                                          plot_folder(d / "b", dict(S_CONFIG, seed=2), [("s", 30, 1), ("s", 40, 2)]),
                                          "--out", "x.png"], "do not overlap; plot those seeds apart"),
    "plot of a corrupt episodes.csv.gz": (lambda d, r, m: ["--plot", corrupt_gzip(copy_of(r, d)), "--out", "x.png"],
                                          "cannot be read (EOFError: Compressed file ended"),
    "plot of an unreadable config.json": (lambda d, r, m: ["--plot", unreadable_config(copy_of(r, d)), "--out", "x.png"],
                                          "config.json cannot be read (JSONDecodeError: "),
    "plot of a config without keys": (lambda d, r, m: ["--plot", plot_folder(d / "nokeys", {"seed": 1}, []),
                                                       "--out", "x.png"], "is not a run's config: it lacks subtasks, target, tasks"),
    "built-in task whose cfg is broken": (lambda d, r, m: m.setitem(msc.TASKS, "s", dict(msc.TASKS["s"], broken="no cfg"))
                                          or ["--target", "s", "--subtasks", "none"], "task 's': no cfg"),
    "battle.wad not built": (lambda d, r, m: m.setitem(msc.TASKS, "battle", dict(msc.TASKS["battle"], wad=str(d / "no.wad")))
                             or ["--subtasks", "none"], "needs scenarios/battle.wad, which is not built"),
    "task on resume": (lambda d, r, m: ["--resume", copy_of(r, d), "--task", f"d={HERE}/scenarios/s.cfg"],
                       "--task cannot be given with --resume"),
    "threads on resume": (lambda d, r, m: ["--resume", copy_of(r, d), "--threads", "3"],
                          "--threads cannot change on --resume"),
    "other tasks on resume": (lambda d, r, m: ["--resume", copy_of(r, d), "--target", "cn"],
                              "trains c+s; --resume continues it with the same tasks"),
}


def corrupt_gzip(run_dir):
    """Its episodes.csv replaced by an episodes.csv.gz cut short -> the folder."""
    data = gzip.compress(open(os.path.join(run_dir, "episodes.csv"), "rb").read())
    os.remove(os.path.join(run_dir, "episodes.csv"))
    with open(os.path.join(run_dir, "episodes.csv.gz"), "wb") as f:
        f.write(data[:len(data) // 2])
    return str(run_dir)


@pytest.mark.parametrize("case", BAD_INPUT)
def test_bad_input_exits_2_with_one_line_before_any_work(case, tmp_path, small_run, monkeypatch, capsys):
    monkeypatch.setattr(msc, "TASKS", dict(msc.TASKS))          # what a case defines or breaks is undone
    make, words = BAD_INPUT[case]
    argv = make(tmp_path, small_run, monkeypatch)
    monkeypatch.chdir(tmp_path)
    before = sorted(os.listdir(tmp_path))
    code = msc.main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and err.startswith("msc_a3c.py: error: "), err
    assert words in err, err
    assert sorted(os.listdir(tmp_path)) == before and not engine_pids(os.getpid())   # not even ./_vizdoom/


@pytest.mark.parametrize("args, words", [
    (["--threads", "100000", "--steps", "10"], "--threads 100000: at most"),
    (["--target", "s", "--subtasks", "none", "--run-dir", ""], "--run-dir, --resume, --out and --record take a path")])
def test_input_whose_refusal_guards_the_machine_is_refused_before_any_engine_starts(tmp_path, args, words):
    """Not refused, these would train (100,000 threads start engines until the machine gives out; an empty folder
    name, the default 16 threads): the command runs in its own process group, killed with it once an engine starts."""
    proc = launch(args)
    deadline = time.time() + left(60)
    while proc.poll() is None:
        if engine_pids(proc.pid) or time.time() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(left(10))
            pytest.fail(f"{args} was not refused before an engine started")
        time.sleep(0.05)
    err = proc.stderr.read()
    assert proc.returncode == 2 and len(err.splitlines()) == 1 and words in err, err
    assert os.listdir(tmp_path) == []                                  # no run folder, not even ./_vizdoom/


def test_bad_input_of_a_real_process_leaves_an_existing_run_dir_untouched(tmp_path):
    run_dir = tmp_path / "mine"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("keep me")
    result = cli("--target", "cn", "--subtasks", "c", "--run-dir", str(run_dir))
    assert result.returncode == 2 and len(result.stderr.splitlines()) == 1
    assert result.stderr.startswith(f"msc_a3c.py: error: run folder {run_dir} exists; choose another --run-dir")
    assert os.listdir(run_dir) == ["notes.txt"] and (run_dir / "notes.txt").read_text() == "keep me"


def test_working_folder_where_the_engine_folder_cannot_be_made_is_refused(tmp_path, monkeypatch, capsys):
    (tmp_path / "_vizdoom").write_text("a file where ViZDoom wants its folder")
    monkeypatch.chdir(tmp_path)
    code = msc.main(["--target", "c", "--subtasks", "none", "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "./_vizdoom/" in err and "File exists" in err
    assert sorted(os.listdir(tmp_path)) == ["_vizdoom"]          # the run folder made, locked and removed


def test_truncated_or_foreign_checkpoint_is_refused(tmp_path, small_run, capsys):
    run_dir = copy_of(small_run, tmp_path)
    path = os.path.join(run_dir, "checkpoint.pt")
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[: len(data) // 2])
    for argv in (["--eval", path], ["--resume", run_dir]):
        code = msc.main(argv)
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1, err
        assert err.startswith(f"msc_a3c.py: error: not a readable msc_a3c checkpoint: {path} (RuntimeError: torch "
                              f"cannot read it: PytorchStreamReader failed"), err
    assert open(path, "rb").read() == data[: len(data) // 2]     # left as it was
    # a file that is no checkpoint: one line, without torch's advice to load it unsafely (weights_only=False)
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    torch.save({"weights": np.zeros(3)}, tmp_path / "numpy.pt")   # a pickle that needs more than tensors
    for name in ("text.pt", "numpy.pt"):
        code = msc.main(["--eval", str(tmp_path / name)])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and "weights_only" not in err, err
        assert err == (f"msc_a3c.py: error: not a readable msc_a3c checkpoint: {tmp_path / name} "
                       f"(UnpicklingError: torch cannot read it as tensors and plain data)"), err


def test_a_run_that_fails_or_an_evaluation_that_fails_exits_1_with_one_line(tmp_path, small_run, monkeypatch, capsys):
    class Broken(CueEnv):
        def step(self, action):
            raise ValueError("a bug in the game")

    monkeypatch.setattr(msc, "training_games", lambda config: Broken)
    assert msc.main(["--resume", copy_of(small_run, tmp_path), "--steps", "400"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("msc_a3c.py: error: the run stopped: thread ") and err[-1].endswith(": ValueError: a bug in the game")
    assert msc.main(["--benchmark", "5", "--target", "c", "--subtasks", "s", "--threads", "2"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("msc_a3c.py: error: the benchmark stopped: thread ") and err[-1].endswith(": ValueError: a bug in the game")
    monkeypatch.setattr(msc, "DoomTask", Broken)                 # evaluation's games
    assert msc.main(["--eval", os.path.join(small_run, "checkpoint.pt"), "--threads", "1",
                     "--out", str(tmp_path / "t.csv")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["msc_a3c.py: error: the evaluation stopped: thread 0 (c): ValueError: a bug in the game"], err
    assert not (tmp_path / "t.csv").exists()
    run_dir = copy_of(small_run, tmp_path, "no-config")               # an OSError of a file says which file
    os.remove(os.path.join(run_dir, "config.json"))
    os.mkdir(os.path.join(run_dir, "config.json"))
    assert msc.main(["--resume", run_dir, "--steps", "400"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"msc_a3c.py: error: [Errno 21] Is a directory: '{run_dir}/config.json'"], err


# ---------------------------------------------------------------------------
# Faults: non-finite loss, resume
# ---------------------------------------------------------------------------
def test_non_finite_gradients_are_never_applied_and_stop_the_run(tmp_path, monkeypatch):
    config = tiny_config(tmp_path, "--steps", "100000")
    start = msc.Training(config, CueEnv).shared                    # the initial weights of the run
    real_loss = msc.a3c_loss
    monkeypatch.setattr(msc, "a3c_loss", lambda *args, **kw: real_loss(*args, **kw) * float("nan"))
    with pytest.raises(msc.Exit, match="non-finite gradients in a row"):
        train(config, make_env=CueEnv)
    state = msc.Training.load(os.path.join(config["run_dir"], "checkpoint.pt"))
    for name, flat in start.items():                              # nothing was applied
        assert torch.equal(state["params"][name], flat)
    assert state["counters"]["T"] > 0


def test_twenty_non_finite_gradients_in_a_row_in_one_thread_stop_the_run_and_a_finite_one_starts_the_count_again(
        tmp_path):
    run, nan, inf = msc.Training(tiny_config(tmp_path), CueEnv), float("nan"), float("inf")
    assert msc.MAX_BAD_UPDATES == 20
    assert not any(run.finite_gradient(0, "c", nan) for _ in range(19))
    assert run.finite_gradient(0, "c", 3.5)                       # finite: applied, and thread 0 counts from 0
    for _ in range(19):                                             # 19 more in thread 0, 19 in thread 2: no stop
        assert not run.finite_gradient(0, "c", inf) and not run.finite_gradient(2, "s", nan)
    with pytest.raises(FloatingPointError, match="^20 non-finite gradients in a row$"):
        run.finite_gradient(0, "c", nan)
    assert run.bad_updates == {"c": 39, "s": 19}                    # every one skipped is counted, by task


def test_a_game_that_never_starts_ends_the_run_with_a_checkpoint(tmp_path):
    config = tiny_config(tmp_path)
    starts = collections.Counter()

    def broken_engine(task, seed):
        starts[threading.current_thread().name] += 1
        if task == "s":
            raise vizdoom.ViZDoomUnexpectedExitException("engine died at start")
        return CueEnv(task, seed)

    with pytest.raises(msc.Exit, match=r"\(s\): 5 starts failed: ViZDoomUnexpectedExitException"):
        train(config, make_env=broken_engine)
    # the s thread that gave up tried five times; the other s thread stopped trying when the run stopped
    s_threads = sorted(n for name, n in starts.items() if name.endswith("-s"))
    assert len(s_threads) == 2 and s_threads[-1] == msc.MAX_GAME_STARTS and s_threads[0] >= 1, starts
    assert all(n == 1 for name, n in starts.items() if name.endswith("-c"))
    assert os.path.isfile(os.path.join(config["run_dir"], "checkpoint.pt"))


@pytest.mark.parametrize("case", ["once", "every time"])
def test_a_game_whose_start_never_returns_is_left_and_replaced_up_to_max_game_starts(tmp_path, monkeypatch, case):
    monkeypatch.setattr(msc, "STALL_SECONDS", 1.0)
    config = tiny_config(tmp_path, "--steps", "300")
    never, made, lock, first = threading.Event(), [], threading.Lock(), []

    def engine(task, seed):                          # an s start whose engine never answers: once, or every time
        with lock:
            first[:] = first or [time.time()]                      # when the first start began
            made.append(task)
            stalls = task == "s" and (case == "every time" or made.count("s") == 1)
        if stalls:
            never.wait(left(60))
        return CueEnv(task, seed)
    try:
        if case == "once":
            counters, run = train(config, make_env=engine)
            assert run.crew.restarts == {"s": 1} and made.count("s") == 3 and min(counters.values()) > 300, counters
        else:
            with pytest.raises(msc.Exit, match=r"\(s\): 5 starts failed: its engine did not answer"):
                train(config, make_env=engine)
            assert time.time() - first[0] < 5 * (1 + 1) + 5 and made.count("s") >= 5   # from the first start
        assert os.path.isfile(os.path.join(config["run_dir"], "checkpoint.pt"))
    finally:
        never.set()


def test_a_thread_that_never_leaves_a_stopped_run_is_named_and_the_run_still_ends(tmp_path, monkeypatch,
                                                                                  signals_handled):
    """A thread stuck where no watchdog looks (here a step that waits without asking its engine): once the run stops,
    run_workers waits JOIN_TICKS for it, then names it in an error after the last checkpoint: the run ends."""
    monkeypatch.setattr(msc, "JOIN_TICKS", 8)                      # 2 s
    config = tiny_config(tmp_path, "--steps", "100000")
    never, stuck, lock = threading.Event(), [], threading.Lock()

    class Hangs(CueEnv):
        def step(self, action):
            if self.task == "s":
                with lock:                                          # a Ctrl-C once both s threads are stuck
                    stuck.append(self)
                    if len(stuck) == 2:
                        os.kill(os.getpid(), signal.SIGINT)
                never.wait(left(60))
            return super().step(action)
    try:
        started = time.time()
        with pytest.raises(msc.Exit, match=r"worker-\d-s did not stop 2 s after the run"):
            train(config, make_env=Hangs)
        assert time.time() - started < 20 and os.path.isfile(os.path.join(config["run_dir"], "checkpoint.pt"))
    finally:
        never.set()


@pytest.mark.parametrize("case", ["never wakes", "wakes when killed", "run stopping"])
def test_a_game_whose_engine_stops_answering_is_replaced_and_the_run_goes_on(tmp_path, monkeypatch, case,
                                                                             signals_handled):
    """One s game's 50th step waits for its engine, holding the only rollout slot: for good (as when ViZDoom
    waits on a lock its killed engine held), until the engine is killed, or while the run is stopped."""
    monkeypatch.setattr(msc, "STALL_SECONDS", 60.0 if case == "run stopping" else 1.0)
    monkeypatch.setattr(msc, "STOP_STALL_SECONDS", 1.0)
    monkeypatch.setattr(msc, "CORES", 0)                          # 0 + 1 = 1 slot for 4 threads
    monkeypatch.setattr(msc, "ROLLOUT_SLOTS_OVER_CORES", 1)
    config = tiny_config(tmp_path, "--steps", "500")
    games, woken, lock = [], threading.Event(), threading.Lock()

    class StallingEnv(CueEnv):
        def __init__(self, task, seed):
            super().__init__(task, seed)
            self.steps, self.killed = 0, False
            with lock:
                self.stalls = task == "s" and not any(g.task == "s" for g in games)
                games.append(self)

        def step(self, action):
            self.steps += 1
            if self.stalls and self.steps == 50:
                self.thread, self.asked = threading.current_thread(), self.asked + 1
                if case == "run stopping":
                    os.kill(os.getpid(), signal.SIGINT)
                woken.wait()
                raise vizdoom.ViZDoomUnexpectedExitException("engine killed")
            return super().step(action)

        def kill(self):
            self.killed = True
            if case == "wakes when killed":
                woken.set()

    unstick = threading.Timer(120, woken.set)                    # without a watchdog: fail, not hang
    unstick.start()
    started = time.time()
    counters, run = train(config, make_env=StallingEnv)
    unstick.cancel()
    stalled = games[[g.task for g in games].index("s")]
    assert stalled.killed and len(run.local) == 2                 # a new slot for the one it holds
    if case == "run stopping":
        assert msc.SIGNALS.first == signal.SIGINT and time.time() - started < 30            # not STALL_SECONDS
        assert not run.crew.restarts and [g.task for g in games].count("s") == 2
    else:
        assert run.crew.restarts == {"s": 1} and [g.task for g in games].count("s") == 3   # one s thread again
        assert counters["c"] > 500 and counters["s"] > 500
    assert stalled.thread.is_alive() == (case != "wakes when killed")   # one that never wakes is left
    woken.set()
    stalled.thread.join(5)
    # it left without handing back the slot it forfeited: one slot, the new one, as the run started with one
    assert not stalled.thread.is_alive() and run.slots.free == [1] and not run.slots.waiting


def test_resume_continues_model_counters_and_log(tmp_path, monkeypatch):
    monkeypatch.setattr(msc, "training_games", lambda config: CueEnv)
    config = tiny_config(tmp_path, "--steps", "200")
    first, _ = train(config, make_env=CueEnv)
    path = os.path.join(config["run_dir"], "checkpoint.pt")
    saved = msc.Training.load(path)
    rows_before = len(open(os.path.join(config["run_dir"], "episodes.csv")).readlines())
    # the layout d83bcae and earlier commits wrote, which every checkpoint still has: flat vectors by network
    assert set(saved) == {"config", "counters", "elapsed", "params", "rmsprop_g", "rng_states"}
    assert set(saved["params"]) == set(saved["rmsprop_g"]) == {"perception", "c", "s"} and "schedules" not in saved["config"]
    args = msc.parse_args(["--resume", config["run_dir"], "--steps", "400"])
    run = msc.Training.resume(args)
    resumed = run.config
    assert resumed["resumes"] == 1 and resumed["lr_heads"] == config["lr_heads"]
    for name in run.shared:                                       # model and RMSProp statistics restored
        assert torch.equal(run.shared[name], saved["params"][name])
        assert torch.equal(run.optimizers[name].g, saved["rmsprop_g"][name])
    assert run.counters == saved["counters"] == first
    second = run.learn()
    assert second["c"] > 400 and second["s"] > 400 and second["T"] > first["T"]
    with open(os.path.join(config["run_dir"], "episodes.csv")) as f:
        lines = f.readlines()
    assert lines[0].startswith("wall_time,task") and sum(l.startswith("wall_time") for l in lines) == 1
    assert len(lines) > rows_before
    times = [float(l.split(",")[0]) for l in lines[1:]]
    assert min(times[rows_before - 1:]) >= max(times[:rows_before - 1])   # wall time goes on across the resume
    assert msc.Training.load(path)["elapsed"] >= saved["elapsed"]
    # --steps 400 goes on from the rates reached (1e-4: every threshold passed), not from 5e-3 again
    for name, counter, end in (("perception", first["T"], 800), ("c", first["c"], 400), ("s", first["s"], 400)):
        rate, start, new_end = resumed["schedules"][name]
        assert rate == pytest.approx(1e-4) and (start, new_end) == (counter, end)
        assert msc.anneal(counter + 10, *resumed["schedules"][name]) == pytest.approx(1e-4)


def test_resume_with_more_steps_anneals_on_from_the_rate_reached():
    reached = {"perception": (1e-3, 0, 2000), "c": (1e-2, 0, 1000)}
    ends = {"perception": (1e-3, 0, 4000), "c": (1e-2, 0, 2000)}       # --steps doubled
    schedule = msc.Training.continued(reached, {"T": 500, "c": 250}, ends)
    # a quarter of the way: 1e-3 - 0.25 * 9e-4 = 7.75e-4 at T = 500; 1e-2 - 0.25 * 9.9e-3 = 7.525e-3 at T_c = 250
    assert schedule["perception"] == pytest.approx((7.75e-4, 500, 4000))
    assert schedule["c"] == pytest.approx((7.525e-3, 250, 2000))
    assert msc.anneal(2250, *schedule["perception"]) == pytest.approx(4.375e-4)   # halfway from 500 to 4000
    assert msc.anneal(2000, *schedule["c"]) == pytest.approx(1e-4)
    # a finished run extended: it stays at the final rate (the old rule jumped back to about 5.5e-4 here)
    assert msc.Training.continued(reached, {"T": 2000, "c": 1000}, ends)["perception"] == pytest.approx((1e-4, 2000, 4000))


class OneStepEnv:
    """Every episode is one step on the same frame (whatever the seed), paying 100 raw for action 0: a run
    interrupted between rollouts and resumed plays on exactly as one that was never stopped."""
    asked = answered = 0
    FRAME = np.random.default_rng(0).integers(0, 256, (msc.HEIGHT, msc.WIDTH), dtype=np.uint8)

    def __init__(self, task, seed, actions=None, interrupt_at=None):
        self.actions, self.interrupt_at = [] if actions is None else actions, interrupt_at

    def reset(self, seed=None):
        return self.FRAME

    def step(self, action):
        self.actions.append(int(action))
        if len(self.actions) == self.interrupt_at:           # in a worker, once train's handler is in
            os.kill(os.getpid(), signal.SIGINT)
        return (100.0 if action == 0 else 0.0), True, None

    def measures(self):
        return {"health": 0.0, "medkits": 0.0}

    def close(self):
        pass

    def kill(self):
        pass


def test_plain_resume_after_ctrl_c_goes_on_as_if_never_stopped(tmp_path, monkeypatch, signals_handled):
    args = ["--target", "c", "--subtasks", "none", "--threads", "1", "--steps", "200",
            "--lr-perception", "2e-3", "--lr-heads", "5e-3"]
    straight, stopped = [], []
    config = msc.make_config(msc.parse_args(args + ["--run-dir", str(tmp_path / "straight")]))
    os.makedirs(config["run_dir"])
    train(config, make_env=lambda task, seed: OneStepEnv(task, seed, straight))
    config = msc.make_config(msc.parse_args(args + ["--run-dir", str(tmp_path / "stopped")]))
    os.makedirs(config["run_dir"])
    with open(os.path.join(config["run_dir"], "config.json"), "w") as f:
        json.dump(config, f)
    counters, run = train(config, make_env=lambda task, seed: OneStepEnv(task, seed, stopped, interrupt_at=80))
    T0 = counters["T"]
    assert msc.SIGNALS.first == signal.SIGINT and 80 <= T0 < 200, T0
    rates = []                                               # (network size, rate) of each RMSProp step
    real_step = msc.SharedRMSProp.step
    monkeypatch.setattr(msc.SharedRMSProp, "step", lambda self, d, lr: (rates.append((d.numel(), lr)),
                                                                         real_step(self, d, lr)))
    monkeypatch.setattr(msc, "training_games", lambda config: lambda task, seed: OneStepEnv(task, seed, stopped))
    assert msc.main(["--resume", config["run_dir"]]) == 0     # no --steps: the usual resume
    # one step a rollout: the first update after the resume is at T = T_c = T0 + 1, of 200 (both thresholds)
    head = msc.TASKS["c"]["n_actions"] + 1
    assert rates[0][1] == pytest.approx(2e-3 + (1e-4 - 2e-3) * (T0 + 1) / 200, rel=1e-12)
    assert rates[1] == (head * (msc.LSTM_SIZE + 1), pytest.approx(5e-3 + (1e-4 - 5e-3) * (T0 + 1) / 200, rel=1e-12))
    assert len(rates) == 2 * (201 - T0)                      # on to T_c = 201, past the threshold
    # the action sampling went on from its saved state: every action after the stop is the one sampled by the
    # run never stopped, and so are the weights and RMSProp statistics at the end
    assert len(stopped) == len(straight) == 201 and stopped == straight
    a = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "stopped" / "checkpoint.pt", weights_only=True)
    assert a["counters"] == b["counters"] == {"T": 201, "c": 201}
    for name in a["params"]:
        assert torch.equal(a["params"][name], b["params"][name]) and torch.equal(a["rmsprop_g"][name], b["rmsprop_g"][name])
    assert b["config"]["resumes"] == 1


def test_a_checkpoint_is_written_on_its_timer_while_the_run_goes_on(tmp_path, monkeypatch):
    config = tiny_config(tmp_path, "--steps", "400")           # about 2 s at 100 steps/s a thread
    where = [os.path.join(config["run_dir"], "checkpoint.pt")]
    seen = {}                                                # mtime -> T of each checkpoint the games saw

    class SlowEnv(CueEnv):
        def step(self, action):
            time.sleep(0.01)
            with contextlib.suppress(OSError):               # not yet written, or being replaced
                mtime = os.stat(where[0]).st_mtime_ns
                if mtime not in seen:
                    seen[mtime] = torch.load(where[0], weights_only=True)["counters"]["T"]
            return super().step(action)

    monkeypatch.setattr(msc, "CHECKPOINT_SECONDS", 0.5)
    monkeypatch.setattr(msc, "TICK_SECONDS", 0.02)            # a timer never started again would save every tick
    saves, save = [], msc.Training.save
    monkeypatch.setattr(msc.Training, "save", lambda run: (saves.append(time.time()), save(run))[1])
    counters, run = train(config, make_env=SlowEnv)
    during = sorted(seen.values())
    assert len(during) >= 2 and 0 < during[0] < during[-1] < counters["T"], (during, counters)
    gaps = np.diff(saves[:-1])                                # the timed ones; the last is the end's
    assert len(gaps) >= 1 and gaps.min() >= 0.45, saves
    # the last checkpoint holds the run as it ended: its counters, weights, RMSProp statistics, RNG states
    state = torch.load(where[0], weights_only=True)
    assert state["counters"] == counters and counters["c"] >= 400 and counters["s"] >= 400
    assert counters["T"] == counters["c"] + counters["s"] and state["config"] == config
    for name in ("perception", "c", "s"):
        assert torch.equal(state["params"][name], run.shared[name])
        assert torch.equal(state["rmsprop_g"][name], run.optimizers[name].g) and state["rmsprop_g"][name].sum() > 0
    assert sorted(state["rng_states"]) == [0, 1, 2, 3] and 0 < state["elapsed"] < 120
    for i, generator in run.crew.generators.items():               # each thread's action sampling goes on from there
        assert torch.equal(state["rng_states"][i], generator.get_state())
    monkeypatch.setattr(msc, "CHECKPOINT_SECONDS", 300.0)     # the default: none within a short run
    seen.clear()
    config = tiny_config(tmp_path, "--steps", "100", name="default")
    where[0] = os.path.join(config["run_dir"], "checkpoint.pt")
    train(config, make_env=SlowEnv)
    assert not seen


def test_resume_with_a_task_is_refused_before_its_lock_file_is_touched(tmp_path, small_run, capsys):
    run_dir = copy_of(small_run, tmp_path)
    lock = os.path.join(run_dir, "trainer.lock")
    with open(lock, "w") as f:
        f.write("12345\n")                                    # the pid another trainer left there
    assert msc.main(["--resume", run_dir, "--task", f"d={HERE}/scenarios/s.cfg"]) == 2
    assert "--task cannot be given with --resume" in capsys.readouterr().err and open(lock).read() == "12345\n"


def test_resuming_a_finished_run_says_so_and_changes_nothing_but_its_lock(tmp_path, small_run, capsys):
    run_dir = copy_of(small_run, tmp_path)
    before = {name: open(os.path.join(run_dir, name), "rb").read() for name in os.listdir(run_dir)}
    T = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)["counters"]["T"]
    for steps in ([], ["--steps", "200"], ["--steps", "150"]):      # its own budget, or less: nothing to train
        assert msc.main(["--resume", run_dir, *steps]) == 0
        assert capsys.readouterr().out == f"{run_dir} has finished at T={T}; a larger --steps trains it on\n"
    after = {name: open(os.path.join(run_dir, name), "rb").read() for name in os.listdir(run_dir)}
    assert after.keys() - {"trainer.lock"} == before.keys() - {"trainer.lock"}
    assert all(after[name] == before[name] for name in before if name != "trainer.lock")


def test_committed_agents_still_load_and_play_the_episodes_they_played_before():
    agents = glob.glob(os.path.join(HERE, "results", "**", "agent.pt"), recursive=True)
    assert len(agents) >= 5, agents
    for path in agents:                              # written by commits from 79a8258 on
        state = msc.Training.load(path)
        local = msc.local_network(state["config"]["tasks"])
        for name, flat in local.flat.items():        # the same flat layout: perception, then each head
            flat.copy_(state["params"][name])
    state = msc.Training.load(os.path.join(HERE, "results", "learning", "runs", "battle-seed1", "agent.pt"))
    played = msc.evaluate(state, 2, seed=100, threads=2)
    # what d83bcae played with this agent (--eval ... --episodes 2 --seed 100): episode by episode
    assert [(r["length"], r["kills"], r["items"]) for r in played] == [(743, 5.0, 3.0), (873, 8.0, 0.0)]
    assert [r["reward"] for r in played] == pytest.approx([4.42, 6.00])

# ---------------------------------------------------------------------------
# Evaluation and plots (issue: Table 1, Figures 4-6)
# ---------------------------------------------------------------------------
def test_seed_band_averages_the_seeds_where_all_have_episodes():
    # seed A: moving average of 2 gives 1, 3, 5 at T_i 20, 30, 40; seed B: 10 at 30, 40, 50.
    # Both have data on [30, 40]: A reads 3, 4, 5 at 30, 35, 40 (linear), B reads 10.
    a = np.array([[10, 0], [20, 2], [30, 4], [40, 6]], dtype=float)
    b = np.array([[20, 10], [30, 10], [40, 10], [50, 10]], dtype=float)
    grid, mean, low, high = msc.seed_band([a, b], smooth=2, points=3)
    assert grid.tolist() == [30, 35, 40]
    assert mean.tolist() == [6.5, 7.0, 7.5] and low.tolist() == [3, 4, 5] and high.tolist() == [10, 10, 10]
    with pytest.raises(ValueError, match="do not overlap"):            # no T_i where both have data
        msc.seed_band([a[:2], b[2:]], smooth=1, points=3)


def test_eval_table_and_plot_on_a_tiny_run(tmp_path, small_run, monkeypatch, capsys):
    config = {"run_dir": copy_of(small_run, tmp_path)}
    monkeypatch.setattr(msc, "DoomTask", CueEnv)                    # evaluation's games
    ckpt = os.path.join(config["run_dir"], "checkpoint.pt")
    n = msc.TASKS["c"]["n_actions"]
    head = torch.zeros((n + 1) * (msc.LSTM_SIZE + 1))          # c's head: weights (n + 1) x 256, then n + 1 biases
    head[-(n + 1)] = 50.0                                       # action 0's logit 50, every other 0: always action 0
    always_0 = checkpoint_with(small_run, tmp_path / "always0.pt", params={"c": head})
    out = tmp_path / "table.csv"
    assert msc.main(["--eval", ckpt, always_0, "--episodes", "4", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Collect Medkits: 4 episodes" in printed and printed.count("c+s") == 2
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 2 and rows[0]["episodes"] == "4" and rows[0]["subtasks"] == "s"
    # each CueEnv episode pays 100 per right choice over 8 steps: a mean in [0, 800]
    assert 0 <= float(rows[0]["reward_mean"]) <= 800 and float(rows[0]["reward_mean"]) % 25 == 0
    assert float(rows[0]["health_mean"]) * 100 == pytest.approx(float(rows[0]["reward_mean"]))
    episodes = list(csv.DictReader(open(tmp_path / "table.episodes.csv")))    # one row per episode played
    assert [int(e["episode"]) for e in episodes] == [1, 2, 3, 4] * 2
    for row in rows:
        rewards = [float(e["reward"]) for e in episodes if e["checkpoint"] == row["checkpoint"]][:4]
        assert sum(rewards) / 4 == pytest.approx(float(row["reward_mean"]), abs=1e-3)
    # the second row is the second agent's: always action 0 earns 100 for each of an episode's 8 cues that is 0,
    # the cues drawn by hand from the episode's seed (CueEnv: one at the reset, one after each step but the last)
    by_hand = []
    for e in episodes[4:]:
        rng = np.random.default_rng(int(e["seed"]))
        by_hand.append(100.0 * sum(int(rng.integers(n)) == 0 for _ in range(8)))
        assert e["checkpoint"] == always_0 and float(e["reward"]) == by_hand[-1]
    assert float(rows[1]["reward_mean"]) == pytest.approx(np.mean(by_hand)) and rows[1]["checkpoint"] == always_0
    assert [e["reward"] for e in episodes[:4]] != [e["reward"] for e in episodes[4:]]   # two agents, two rows
    assert not [n for n in os.listdir(tmp_path) if n.endswith(".tmp")]
    table = out.read_bytes()
    code = msc.main(["--eval", ckpt, "--out", str(out)])                       # never overwrites a table
    assert code == 2 and f"{out} exists" in capsys.readouterr().err and out.read_bytes() == table
    # stopped while writing the table: no half table that reads as a finished evaluation
    class StoppedWriter(csv.DictWriter):
        def writerows(self, rows):
            if "checkpoint" in self.fieldnames and "episode" not in self.fieldnames:
                raise KeyboardInterrupt
            super().writerows(rows)
    with monkeypatch.context() as patch, pytest.raises(KeyboardInterrupt):
        patch.setattr(msc.csv, "DictWriter", StoppedWriter)
        msc.main(["--eval", ckpt, "--episodes", "2", "--out", str(tmp_path / "stopped.csv")])
    assert not (tmp_path / "stopped.csv").exists()
    assert len(list(csv.DictReader(open(tmp_path / "stopped.episodes.csv")))) == 2
    os.remove(out)                                                 # nor the episodes beside it
    code = msc.main(["--eval", ckpt, "--out", str(out)])
    assert code == 2 and f"{tmp_path / 'table.episodes.csv'} exists" in capsys.readouterr().err
    png = tmp_path / "curves.png"
    assert msc.main(["--plot", config["run_dir"], "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    # a finished run kept small: episodes.csv.gz reads as episodes.csv did, and plots
    plain = os.path.join(config["run_dir"], "episodes.csv")
    rows = list(csv.DictReader(open(plain)))
    with open(plain, "rb") as f, gzip.open(plain + ".gz", "wb") as g:
        g.write(f.read())
    os.remove(plain)
    assert msc.episode_rows(config["run_dir"]) == rows and len(rows) > 10
    assert msc.main(["--plot", config["run_dir"], "--out", str(tmp_path / "again.png")]) == 0
    # resumed after that: a new episodes.csv beside the .gz; both are read, the compressed first
    later = [dict(r, T=str(int(r["T"]) + 10 ** 6)) for r in rows[:3]]
    with open(plain, "w", newline="") as f:
        writer = csv.DictWriter(f, msc.CSV_FIELDS)
        writer.writeheader()
        writer.writerows(later)
    assert msc.episode_rows(config["run_dir"]) == rows + later
    assert msc.main(["--plot", config["run_dir"], "--out", str(tmp_path / "both.png")]) == 0


def test_status_line_shows_fraction_done_and_time_left_from_the_last_minute(monkeypatch):
    monkeypatch.setattr(msc.time, "time", lambda: 1000.0)
    # s with c, a thread each: Threshold 1,000 each, 2,000 steps in all; T, T_s and T_c all different
    run = msc.Training(msc.make_config(msc.parse_args(["--target", "s", "--subtasks", "c", "--steps", "1000",
                                                                  "--threads", "2"])))
    run.counters.update(T=500, s=300, c=200)
    # 300 steps in the last 60 s (5/s): 1500 left take 300 s; the last 10 s ran at 50/10 = 5 steps/s too
    line, point, curves = run.status(900.0, [(940.0, 200), (990.0, 450)])
    assert point == (1000.0, 500)
    assert "T=500 25.0% 5m00s left 5 steps/s 20 frames/s" in line, line
    assert "| s: T_i=300 lr=7.03e-03 R=- | c: T_i=200 lr=8.02e-03 R=-" in line, line
    # the same numbers as curves (--tensorboard): eta^p at a quarter of T's 2,000, eta_s at 0.3, eta_c at 0.2, by hand
    assert curves == pytest.approx({"agent steps per s": 5.0, "learning rate/perception": 1e-3 - 0.25 * 9e-4,
                                    "learning rate/s": 1e-2 - 0.3 * 9.9e-3, "learning rate/c": 1e-2 - 0.2 * 9.9e-3})
    assert msc.duration(3725) == "1h02m" and msc.duration(59.6) == "1m00s" and msc.duration(42) == "42s"


# ---------------------------------------------------------------------------
# Real ViZDoom: every task trains a few hundred steps and leaves its files
# ---------------------------------------------------------------------------
def test_real_vizdoom_run_of_every_task(tmp_path):
    # From a fresh working folder: four engines starting at once there once raced to create ./_vizdoom/,
    # and the loser crashed the process (CI, ViZDoom 1.3.2).
    run_dir = tmp_path / "all"
    # 540 steps a task: c, cn and s each end an episode by then (Shoot's time limit is 525 steps; a random policy
    # dies in about 96 in c and cn); Battle's take 2,625 (its time limit): the next test logs them
    result = cli("--target", "battle", "--subtasks", "c,cn,s", "--threads", "4", "--steps", "540",
                 "--run-dir", str(run_dir), "--seed", "3", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "_vizdoom").is_dir() and "Failed to create" not in result.stderr
    assert "checkpoint:" in result.stdout
    config = json.load(open(run_dir / "config.json"))
    assert config["tasks"] == ["battle", "c", "cn", "s"] and config["thread_tasks"] == ["battle", "c", "cn", "s"]
    assert config["lr_perception"] == 1e-3 and set(config["lr_heads"].values()) == {1e-2}   # the fixed defaults
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert all(state["counters"][t] > 540 for t in config["tasks"])
    rows = list(csv.DictReader(open(run_dir / "episodes.csv")))
    assert {"c", "cn", "s"} <= {r["task"] for r in rows}, [r["task"] for r in rows]
    for r in rows:
        if r["task"] in ("c", "cn"):
            assert r["health"] != "" and r["medkits"] != "" and r["kills"] == ""
        if r["task"] == "s":
            assert r["kills"] in ("0.0", "1.0") and int(r["length"]) <= 2100 // msc.FRAME_SKIP


def test_a_battle_episode_is_logged_with_its_measures(tmp_path):
    class ShortBattle(msc.DoomTask):            # the real game, its episodes cut to 400 tics (100 agent steps)
        def __init__(self, task, seed):
            super().__init__(task, seed)
            self.game.set_episode_timeout(400)

    config = msc.make_config(msc.parse_args(["--target", "battle", "--subtasks", "none", "--threads", "1",
                                             "--steps", "250", "--run-dir", str(tmp_path / "battle")]))
    os.makedirs(config["run_dir"])
    train(config, make_env=ShortBattle)
    rows = list(csv.DictReader(open(tmp_path / "battle" / "episodes.csv")))
    assert len(rows) >= 2 and all(int(r["length"]) <= 100 for r in rows)
    assert all(r["kills"] != "" and r["items"] != "" and r["health"] != "" and r["medkits"] == "" for r in rows)
    assert [int(r["T_i"]) for r in rows] == sorted(int(r["T_i"]) for r in rows)


def stock_task(folder, name="defend_the_center"):
    """A copy of one of ViZDoom's stock scenarios (cfg and map) in `folder`, and its button count read from
    the cfg's text."""
    import shutil
    for ext in ("cfg", "wad"):
        shutil.copy(os.path.join(vizdoom.scenarios_path, f"{name}.{ext}"), folder / f"{name}.{ext}")
    text = open(folder / f"{name}.cfg").read()
    buttons = text.split("available_buttons")[1].split("{")[1].split("}")[0].split()
    return folder / f"{name}.cfg", len(buttons)


def afresh(monkeypatch, *argv):
    """msc.main(argv) in this process as in a new one: with the built-in tasks only."""
    monkeypatch.setattr(msc, "TASKS", dict(BUILT_IN_TASKS))
    return msc.main([str(a) for a in argv])


def refused(monkeypatch, capsys, *argv):
    """What afresh(argv) says: one line, exit status 2."""
    code = afresh(monkeypatch, *argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    return err


def test_a_defined_task_trains_as_master_and_as_slave_and_its_run_remembers_it(tmp_path, monkeypatch, capsys):
    cfg, n_buttons = stock_task(tmp_path)
    assert n_buttons == 3                                   # TURN_LEFT TURN_RIGHT ATTACK
    run = tmp_path / "dtc+s"
    result = cli("--task", f"dtc={cfg}:0.1", "--target", "dtc", "--subtasks", "s", "--threads", "2",
                 "--steps", "250", "--run-dir", str(run), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    config = json.load(open(run / "config.json"))
    assert config["tasks"] == ["dtc", "s"] and config["reward_scale"] == {"dtc": 0.1, "s": 0.01}
    assert config["task_defs"]["dtc"]["cfg"] == str(cfg) and config["task_defs"]["dtc"]["scale"] == 0.1
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["params"]["dtc"].numel() == (msc.LSTM_SIZE + 1) * (n_buttons + 1)   # policy rows and the value
    rows = [r for r in csv.DictReader(open(run / "episodes.csv")) if r["task"] == "dtc"]
    assert rows and all(r["kills"] != "" and r["items"] != "" and r["health"] != "" for r in rows)
    monkeypatch.chdir(tmp_path)
    # the reverse: a built-in master, the defined task as its slave
    assert afresh(monkeypatch, "--task", f"dtc={cfg}", "--target", "s", "--subtasks", "dtc", "--threads", "2",
                  "--steps", "100", "--run-dir", tmp_path / "s+dtc") == 0
    assert torch.load(tmp_path / "s+dtc" / "checkpoint.pt", weights_only=True)["counters"]["dtc"] > 100
    # evaluation and resume without --task: the run's definition is used
    capsys.readouterr()
    assert afresh(monkeypatch, "--eval", run / "checkpoint.pt", "--episodes", "1", "--out", tmp_path / "t.csv") == 0
    printed = capsys.readouterr().out
    assert "Frag" in printed and "dtc+s" in printed
    assert afresh(monkeypatch, "--plot", run, "--out", tmp_path / "curves.png") == 0
    assert (tmp_path / "curves.png").stat().st_size > 0
    T = state["counters"]["T"]
    assert afresh(monkeypatch, "--resume", run, "--steps", "300") == 0
    assert torch.load(run / "checkpoint.pt", weights_only=True)["counters"]["T"] > T
    # a cfg that changed since, or that moved: one line and exit 2, the checkpoint untouched
    before = (run / "checkpoint.pt").read_bytes()
    with open(cfg, "a") as f:
        f.write("living_reward = 1\n")
    assert "changed since the run defined task 'dtc'" in refused(monkeypatch, capsys, "--resume", run)
    assert "changed since the run defined task 'dtc'" in refused(monkeypatch, capsys, "--eval", run / "checkpoint.pt",
                                                                  "--out", tmp_path / "u.csv")
    os.rename(cfg, tmp_path / "moved.cfg")
    assert f"{cfg} not found" in refused(monkeypatch, capsys, "--eval", run / "checkpoint.pt", "--out", tmp_path / "v.csv")
    assert (run / "checkpoint.pt").read_bytes() == before


@pytest.mark.parametrize("make, words", [
    (lambda d: "dtc", "expected NAME=PATH.cfg[:SCALE]"),
    (lambda d: "=x.cfg", "expected NAME=PATH.cfg[:SCALE]"),
    (lambda d: f"c={d / 'defend_the_center.cfg'}", "the name of a built-in task"),
    (lambda d: f"a b={d / 'defend_the_center.cfg'}", "NAME of letters"),
    (lambda d: f"dtc={d / 'none.cfg'}", "not a readable file"),
    (lambda d: f"dtc={d}", "not a readable file"),                          # a folder
    (lambda d: f"dtc={d / 'defend_the_center.cfg'}:0", "SCALE"),
    (lambda d: f"dtc={d / 'defend_the_center.cfg'}:-1", "SCALE"),
    (lambda d: f"dtc={d / 'defend_the_center.cfg'}:big", "SCALE"),
    (lambda d: f"dtc={d / 'defend_the_center.cfg'}:pickups=-1", "pickups=REWARD takes a number >= 0"),
    (lambda d: f"dtc={d / 'defend_the_center.cfg'}:0.1:pickups=many", "pickups=REWARD takes a number >= 0"),
    (lambda d: f"dtc={d / 'garbage.cfg'}", "ViZDoom cannot load"),
    (lambda d: f"dtc={d / 'nomap.cfg'}", "names no map that exists"),
    (lambda d: f"dtc={d / 'nobuttons.cfg'}", "no available_buttons"),
])
def test_bad_task_definitions_exit_2_with_one_line_before_any_game(tmp_path, make, words, monkeypatch, capsys):
    monkeypatch.setattr(msc, "TASKS", dict(msc.TASKS))
    stock_task(tmp_path)
    (tmp_path / "garbage.cfg").write_text("doom_scenario_path = defend_the_center.wad\nthis is = not { a key\n")
    (tmp_path / "nomap.cfg").write_text("doom_scenario_path = nowhere.wad\navailable_buttons = { ATTACK }\n")
    (tmp_path / "nobuttons.cfg").write_text("doom_scenario_path = defend_the_center.wad\n")
    monkeypatch.chdir(tmp_path)
    code = msc.main(["--task", make(tmp_path), "--target", "dtc", "--subtasks", "none", "--threads", "1",
                     "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and words in err, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "_vizdoom").exists() and not engine_pids(os.getpid())


def test_eval_plays_the_same_episodes_on_one_game_and_on_three():
    torch.manual_seed(2)
    net = msc.MasterSlaveNet({"s": 6})
    state = {"config": {"target": "s", "tasks": ["s"]},
             "params": {k: v.clone() for k, v in msc.parameter_groups(net).items()}}
    one = msc.evaluate(state, 3, seed=3, threads=1)
    three = msc.evaluate(state, 3, seed=3, threads=3)
    assert one == three and [r["episode"] for r in one] == [1, 2, 3]
    assert len({(r["reward"], r["length"]) for r in one}) > 1        # the episodes differ from each other
    other = msc.evaluate(state, 3, seed=4, threads=2)               # another seed plays other episodes
    assert [(r["reward"], r["length"]) for r in other] != [(r["reward"], r["length"]) for r in one]


def test_eval_records_the_episode_it_plays(tmp_path, monkeypatch, capsys):
    run_dir, movie, table = tmp_path / "s", tmp_path / "s.webp", tmp_path / "s.csv"
    assert afresh(monkeypatch, "--target", "s", "--subtasks", "none", "--threads", "1", "--steps", "30",
                  "--run-dir", run_dir) == 0
    assert afresh(monkeypatch, "--eval", run_dir / "checkpoint.pt", "--episodes", "1", "--seed", "4",
                  "--record", movie, "--out", table) == 0
    from PIL import Image
    length = float(next(csv.DictReader(open(table)))["length_mean"])
    with Image.open(movie) as image:
        assert image.format == "WEBP" and image.size == (160, 120 + msc.RECORD_CAPTION)
        assert image.n_frames == length and 1 <= length <= 2100 // msc.FRAME_SKIP
        first = np.asarray(image.convert("L"))[:120].astype(float)
    # the first screen of the episode played (evaluation seed 4, episode 0), not of another episode's seed
    game, errors = msc.DoomTask("s", 0), []
    for episode in range(4):
        game.reset(int(np.random.SeedSequence([4, episode]).generate_state(1)[0]))
        errors.append(np.abs(first - game.screen).mean())
    game.close()
    assert errors[0] < 8 and errors[0] == min(errors), errors     # lossy WebP, but that very picture
    capsys.readouterr()
    assert "exists" in refused(monkeypatch, capsys, "--eval", run_dir / "checkpoint.pt", "--record", movie,
                               "--out", tmp_path / "x.csv")
    assert not (tmp_path / "x.csv").exists()


def test_a_recording_stops_at_its_step_cap_across_episodes(tmp_path, small_run, monkeypatch, capsys):
    class ShownCueEnv(CueEnv):
        @property
        def screen(self):                                # the screen a player sees: grey level 20 x step
            return np.full((120, 160), 20 * self.t, np.uint8)

    monkeypatch.setattr(msc, "DoomTask", ShownCueEnv)
    monkeypatch.setattr(msc, "RECORD_MAX_STEPS", 12)
    movie = tmp_path / "c.webp"
    assert msc.main(["--eval", os.path.join(small_run, "checkpoint.pt"), "--episodes", "3", "--record", str(movie),
                     "--out", str(tmp_path / "c.csv")]) == 0
    assert f"recording: {movie} (the first 12 agent steps of 2 episodes, " in capsys.readouterr().out
    from PIL import Image
    with Image.open(movie) as image:                     # all 8 steps of episode 1, the first 4 of episode 2
        assert image.n_frames == 12
        levels = []
        for k in range(12):
            image.seek(k)
            levels.append(round(float(np.asarray(image.convert("L"))[:120].mean()) / 20))
    assert levels == [0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3], levels
    assert len(list(csv.DictReader(open(tmp_path / "c.episodes.csv")))) == 3   # all 3 episodes still played


def test_benchmark_prints_a_parseable_line(capsys):
    assert msc.main(["--benchmark", "0.5", "--target", "s", "--subtasks", "c", "--threads", "2"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in printed[1:5]] == ["env", "act", "train1", "train"]
    last = printed[-1]
    assert last.startswith("benchmark: env=") and "steps/s scaling=" in last
    numbers = dict(kv.split("=") for kv in last.replace(" steps/s", "").split()[1:])
    assert all(float(numbers[k]) > 0 for k in ("env", "act", "train1", "train"))
    assert float(numbers["env"]) > float(numbers["train"])


# ---------------------------------------------------------------------------
# Faults with real processes: Ctrl-C, SIGTERM, a killed engine
# ---------------------------------------------------------------------------
def engine_pids(pid):
    """The vizdoom engine processes whose parent is pid."""
    out = subprocess.run(["ps", "-o", "pid=,comm=", "--ppid", str(pid)], capture_output=True, text=True,
                         timeout=10).stdout
    return [int(line.split()[0]) for line in out.splitlines() if "vizdoom" in line]


def surviving(pids, wait=3.0):
    """Those of pids still running (zombies count as gone) after up to `wait` seconds."""
    def running(pid):
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False
    deadline = time.time() + wait
    while any(running(p) for p in pids) and time.time() < deadline:
        time.sleep(0.1)
    return [p for p in pids if running(p)]


def wait_for(condition, seconds=60, what="it"):
    """Poll `condition` until it holds; fail the test, naming `what`, if it does not within `seconds`."""
    deadline = time.time() + left(seconds)
    while not condition():
        assert time.time() < deadline, f"waited {seconds} s for {what}"
        time.sleep(0.1)


def episodes_logged(run_dir):
    """The number of episode rows in a run folder's episodes.csv (0 before it exists)."""
    with contextlib.suppress(OSError), open(run_dir / "episodes.csv") as f:
        return sum(1 for _ in f) - 1
    return 0


STARTED = []   # the process groups the tests start (start_training), each killed at the test's end


@pytest.fixture(autouse=True)
def no_process_left():
    """Whatever a test asserts, every process group it started is killed when it ends: no trainer outlives it."""
    yield
    while STARTED:
        proc = STARTED.pop()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(left(10))


def launch(args, patch=""):
    """msc_a3c.py's command line with `args`, in its own process group (as in a terminal); patch: statements run on
    msc_a3c before main (its settings, say)."""
    argv = [os.path.join(HERE, "msc_a3c.py"), *args]
    if patch:
        argv = ["-c", f"import os, signal, sys; sys.path.insert(0, {HERE!r}); import msc_a3c; {patch}; "
                "sys.argv = sys.argv[1:]; status = msc_a3c.main(); sys.stdout.flush(); sys.stderr.flush(); "
                "os._exit(status)", *argv]                                  # as msc_a3c.py's own __main__
    proc = subprocess.Popen([sys.executable, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=killed_with_the_tests)
    STARTED.append(proc)
    return proc


def killed_with_the_tests():
    """In the child: SIGKILL when the test process dies (pytest-timeout's thread method ends it with os._exit, which
    runs no teardown), so that no trainer outlives the suite."""
    ctypes.CDLL(None).prctl(1, signal.SIGKILL)                     # PR_SET_PDEATHSIG


def start_training(run_dir, threads="2", steps="1000000", patch="", tasks=("s", "c"), extra=(), wait=True):
    """The command line training s with c (launch), returned once its engines are up and its first episode is logged
    (wait)."""
    proc = launch(["--target", tasks[0], "--subtasks", tasks[1], "--threads", threads, "--steps", steps,
                   "--run-dir", str(run_dir), *extra], patch)

    def up():
        if proc.poll() is not None:                 # died at start: say why, not "waited 60 s"
            pytest.fail(f"the trainer ended at start with {proc.returncode}: {proc.stderr.read()}")
        return len(engine_pids(proc.pid)) == int(threads) and episodes_logged(run_dir) > 0
    if wait:
        wait_for(up, what="the trainer's engines and first episode")
    return proc


def read_until(stream, words, seconds, times=1):
    """Read `stream` in a thread until `times` lines have held `words` (or any of a tuple of them), for at most
    `seconds` -> whether they came, and the lines read so far (up to and including the last such line)."""
    lines, found = [], threading.Event()

    def read():
        seen = 0
        for line in stream:
            lines.append(line)
            seen += any(w in line for w in ((words,) if isinstance(words, str) else words))
            if seen == times:
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    return found.wait(left(seconds)), lines


def lines_until(stream, words, seconds=60):
    """The lines read from `stream` up to and including the first that holds `words`, or any of a tuple of them (a
    test fails without it)."""
    found, lines = read_until(stream, words, seconds)
    assert found, f"no line with {words!r} in {seconds} s: {''.join(lines)}"
    return lines


@pytest.mark.parametrize("sig, group", [(signal.SIGINT, False), (signal.SIGTERM, False), (signal.SIGINT, True),
                                        (signal.SIGINT, "timeout")])
def test_signal_stops_cleanly_with_a_checkpoint(tmp_path, sig, group):
    run_dir = tmp_path / "sig"
    proc = start_training(run_dir)
    engines = engine_pids(proc.pid)
    sent = time.time()
    if group == "timeout":                     # timeout(1): the trainer, then its whole group; the second
        os.kill(proc.pid, sig)                 # may land after the first was handled, and is no second Ctrl-C
        time.sleep(0.02)
        os.killpg(proc.pid, sig)
    elif group:                                # a terminal's Ctrl-C: the engines get SIGINT too
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=left(30))
    assert time.time() - sent < 10
    assert proc.returncode == 128 + sig
    assert f"checkpoint: {run_dir / 'checkpoint.pt'}" in out
    assert "restarting" not in err, err                          # no game is restarted while stopping
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["counters"]["T"] > 0
    assert not surviving(engines), "an engine outlived the trainer"


@pytest.mark.parametrize("when", ["while stopping", "after the checkpoint"])
def test_second_ctrl_c_exits_at_once_and_keeps_the_checkpoint(tmp_path, when):
    run_dir = tmp_path / "twice"
    # while stopping: the last checkpoint takes 5 s to write, so that the second Ctrl-C lands before it is; after
    # the checkpoint: the trainer lingers 30 s after it, so that only the second Ctrl-C can end it within 2 s
    patch = ("import time; end = msc_a3c.Training.end; "
             "msc_a3c.Training.end = lambda run: (end(run), time.sleep(30))[0]") if when == "after the checkpoint" \
        else ("import time; save = msc_a3c.Training.save; "
              "msc_a3c.Training.save = lambda run: (time.sleep(5), save(run))[1]")
    proc = start_training(run_dir, threads="3", patch=patch)
    engines = engine_pids(proc.pid)
    proc.send_signal(signal.SIGINT)
    if when == "while stopping":
        lines_until(proc.stderr, "SIGINT: stopping (again to quit at once)")
        time.sleep(msc.SAME_SIGNAL_SECONDS + 0.1)                # not timeout(1)'s echo of the first
    else:
        lines_until(proc.stdout, "checkpoint:")
    sent = time.time()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=left(30))
    assert time.time() - sent < 2, time.time() - sent            # at once
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert proc.returncode == 130, err
    assert not surviving(engines), "an engine outlived the trainer"
    if when == "while stopping":                                 # no checkpoint yet, and no half of one
        assert sorted(os.listdir(run_dir)) == ["config.json", "episodes.csv", "trainer.lock"]
    else:
        assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["counters"]["T"] > 0


@pytest.mark.parametrize("command, sig", [("eval", signal.SIGINT), ("benchmark", signal.SIGTERM)])
def test_eval_and_benchmark_stop_on_a_signal_without_a_traceback(tmp_path, command, sig):
    table = tmp_path / "table.csv"
    if command == "eval":
        args = ["--eval", os.path.join(HERE, "results", "learning", "runs", "battle-seed1", "agent.pt"),
                "--episodes", "1000", "--out", str(table)]
    else:
        args = ["--benchmark", "60", "--target", "s", "--subtasks", "c", "--threads", "2"]
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, "msc_a3c.py"), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    STARTED.append(proc)
    wait_for(lambda: engine_pids(proc.pid), what="an engine")
    engines = engine_pids(proc.pid)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=left(30))
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err, err
    assert not table.exists()                                    # no half table
    assert not surviving(engines), "an engine outlived the command"


@pytest.mark.parametrize("moment, sig", [
    ("while parsing", signal.SIGTERM), ("while the networks compile", signal.SIGINT),
    ("while torch compiles", signal.SIGTERM), ("while torch compiles", signal.SIGINT),
    ("while games start", signal.SIGINT)])
def test_a_stop_at_any_moment_of_an_evaluation_ends_it_within_10_s_with_no_table(tmp_path, moment, sig):
    table, recording = tmp_path / "table.csv", tmp_path / "x.webp"
    proc = launch(["--eval", os.path.join(HERE, "results", "learning", "runs", "battle-seed1", "agent.pt"),
                   "--episodes", "3", "--out", str(table), "--record", str(recording)], signal_at(sig, START_UP[moment]))
    _, err = proc.communicate(timeout=left(60))
    assert proc.returncode == 128 + sig and ended_within(err, 10), err
    assert "Traceback" not in err, err
    assert not table.exists() and not recording.exists() and not os.path.exists(msc.episodes_path(str(table)))


@pytest.mark.parametrize("fault", ["killed", "stops answering"])
def test_an_engine_that_dies_or_stops_answering_is_replaced_and_the_run_goes_on(tmp_path, fault):
    run_dir = tmp_path / "fault"
    proc = start_training(run_dir, patch="msc_a3c.STALL_SECONDS = 3")
    victim = engine_pids(proc.pid)[0]
    try:
        os.kill(victim, signal.SIGKILL if fault == "killed" else signal.SIGSTOP)   # SIGSTOP: its call waits for good
        # ViZDoom raises, or now and then a killed engine's game waits for good too, and the watchdog takes over
        words = "has not answered for 3 s; killing it and starting the thread again"
        seen = "".join(lines_until(proc.stderr, ("restarting it", words), seconds=30))
        assert ("game failed" in seen and "restarting it" in seen) or words in seen, seen
        thread = re.findall(r"thread (\d+) \(", seen)[-1]            # the one replaced
        wait_for(lambda: len(engine_pids(proc.pid)) == 2, what="the replacement engine")
        logged = episodes_logged(run_dir)

        def replaced_thread_plays():
            return any(r["thread"] == thread for r in list(csv.DictReader(open(run_dir / "episodes.csv")))[logged:])
        wait_for(replaced_thread_plays, what=f"an episode of thread {thread} after the restart")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=left(30))
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "restarts=1" in out.splitlines()[-2] and not surviving([victim], wait=0)


def first_engine(proc):
    """The pid of `proc`'s first engine, found within milliseconds of its start: before its first answer."""
    deadline = time.time() + left(30)
    while not (pids := engine_pids(proc.pid)):
        assert proc.poll() is None and time.time() < deadline, "no engine started"
        time.sleep(0.001)
    return min(pids)


@pytest.mark.parametrize("end", ["at its thresholds", "on SIGTERM while the start is stuck"])
def test_an_engine_that_never_answers_its_start_is_left_and_its_thread_replaced(tmp_path, end):
    """ViZDoom waits on a new engine's first answer with no deadline: watch_engines gives up on it after
    STALL_SECONDS, leaves its engine alone (Starting: killing it would crash the trainer) and starts the thread
    again; the cleaner kills the engine once the trainer has gone."""
    run_dir = tmp_path / "stuck"
    stall = 3 if end == "at its thresholds" else 600            # stopping: STOP_STALL_SECONDS alone applies
    proc = start_training(run_dir, steps="3000" if end == "at its thresholds" else "1000000",
                          patch=f"msc_a3c.STALL_SECONDS = {stall}", tasks=("s", "none"), wait=False)
    victim = first_engine(proc)
    os.kill(victim, signal.SIGSTOP)
    stopped = time.time()
    if end == "at its thresholds":
        seen = "".join(lines_until(proc.stderr, "its start for 3 s; leaving it and starting the thread again", 13))
        assert time.time() - stopped < 3 + 10 and re.search(r"thread \d \(s\)", seen), seen
        out, err = proc.communicate(timeout=left(60))
        assert proc.returncode == 0, err
    else:
        time.sleep(1)
        sent = time.time()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=left(30))
        assert proc.returncode == 143 and time.time() - sent < 10, err
        assert "its start for 5 s; leaving it" in err, err                  # STOP_STALL_SECONDS, not STALL_SECONDS
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert f"checkpoint: {run_dir / 'checkpoint.pt'}" in out and (state["counters"]["s"] >= 3000) == (
        end == "at its thresholds"), out
    assert "Traceback" not in err and not surviving([victim], wait=5), "the stuck engine outlived the trainer"


def test_vizdoom_crashes_if_an_engine_dies_in_its_start_so_the_trainer_never_kills_one_there(tmp_path):
    """ViZDoom 1.3.2's init, on its engine's exit, calls close(), which reads a game state not yet made: SIGSEGV.
    Why Starting.kill does nothing and worker threads block SIGINT and SIGTERM (their engines inherit the mask)."""
    script = ("import os, threading, time, vizdoom; game = vizdoom.DoomGame(); "
              "game.load_config(os.path.join(vizdoom.scenarios_path, 'basic.cfg')); game.set_window_visible(False); "
              "threading.Thread(target=game.init, daemon=True).start(); time.sleep(30)")
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True, start_new_session=True)
    STARTED.append(proc)
    victim = first_engine(proc)
    os.kill(victim, signal.SIGKILL)
    proc.communicate(timeout=left(30))
    assert proc.returncode == -signal.SIGSEGV


def test_a_terminal_ctrl_c_while_engines_start_stops_the_run_without_a_crash(tmp_path):
    """A Ctrl-C goes to the whole process group, engines too: one in its start-up must not die of it (the crash
    above); the trainer stops them itself."""
    run_dir = tmp_path / "ctrl-c"
    proc = start_training(run_dir, tasks=("s", "none"), wait=False)
    engines = [first_engine(proc)]
    os.killpg(proc.pid, signal.SIGINT)
    sent = time.time()
    out, err = proc.communicate(timeout=left(30))
    assert proc.returncode == 130 and time.time() - sent < 10, err
    assert "Traceback" not in err and f"checkpoint: {run_dir / 'checkpoint.pt'}" in out, (out, err)
    assert not surviving(engines), "an engine outlived the trainer"


def test_a_second_trainer_of_a_run_is_refused_while_eval_and_plot_still_read_it(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "busy"
    proc = start_training(run_dir, patch="msc_a3c.CHECKPOINT_SECONDS = 1")
    try:
        wait_for(lambda: (run_dir / "checkpoint.pt").exists(), what="the first checkpoint")
        second = cli("--resume", str(run_dir), "--steps", "2000000")
        assert second.returncode == 3 and second.stdout == "", second
        assert second.stderr == (f"msc_a3c.py: error: run folder {run_dir} is being trained by process {proc.pid}; "
                                 f"wait for it, or stop it first\n")
        monkeypatch.chdir(tmp_path)                                # they only read the run
        assert msc.main(["--eval", str(run_dir / "checkpoint.pt"), "--episodes", "1", "--out", "t.csv"]) == 0
        assert msc.main(["--plot", str(run_dir), "--out", "curves.png"]) == 0
        assert (tmp_path / "t.csv").exists() and (tmp_path / "curves.png").exists()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=left(30))
    rows = list(csv.DictReader(open(run_dir / "episodes.csv")))
    assert [int(r["T"]) for r in rows] == sorted(int(r["T"]) for r in rows)   # one writer
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["config"]["resumes"] == 0
    import fcntl
    with open(run_dir / "trainer.lock") as lock:                  # it died with its holder
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)


def board_episodes(run_dir, task):
    """The (T_i, reward) of each episode in a run's TensorBoard curves of `task`, as TensorBoard reads them."""
    EventAccumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator").EventAccumulator
    board = EventAccumulator(str(run_dir / "tensorboard" / f"task-{task}"))
    board.Reload()
    return sorted((e.step, round(e.value, 3)) for e in board.Scalars("reward"))


def csv_episodes(rows, task):
    return sorted((int(r["T_i"]), round(float(r["reward"]), 3)) for r in rows if r["task"] == task)


def test_a_trainer_killed_after_its_checkpoint_resumes_with_no_row_of_the_future_it_lost(tmp_path):
    run_dir = tmp_path / "killed"
    once = ("save = msc_a3c.Training.save; msc_a3c.CHECKPOINT_SECONDS = 1; msc_a3c.Training.save = "
            "lambda run: (setattr(msc_a3c, 'CHECKPOINT_SECONDS', 1e9), save(run))[1]")   # one timed checkpoint
    proc = start_training(run_dir, patch=once, extra=["--tensorboard"])
    wait_for(lambda: (run_dir / "checkpoint.pt").exists(), what="the timed checkpoint")
    T = torch.load(run_dir / "checkpoint.pt", weights_only=True)["counters"]["T"]
    wait_for(lambda: sum(int(r["T"]) > T for r in csv.DictReader(open(run_dir / "episodes.csv"))) >= 3,
             what="three episodes past the checkpoint")
    proc.send_signal(signal.SIGKILL)                        # an out-of-memory kill, a power cut
    proc.wait(left(30))
    killed = list(csv.DictReader(open(run_dir / "episodes.csv")))
    counters = torch.load(run_dir / "checkpoint.pt", weights_only=True)["counters"]
    kept = [r for r in killed if int(r["T"]) <= counters["T"]]
    lost = killed[len(kept):]
    assert killed[:len(kept)] == kept and len(lost) >= 3 and all(int(r["T"]) > counters["T"] for r in lost)
    steps = max(counters["s"], counters["c"]) + 2000            # an s episode lasts at most 525 steps: one ends
    result = cli("--resume", str(run_dir), "--steps", str(steps), timeout=120)
    assert result.returncode == 0, result.stderr
    rows = list(csv.DictReader(open(run_dir / "episodes.csv")))
    Ts = [int(r["T"]) for r in rows]
    assert Ts == sorted(Ts), "T fell: the killed trainer's rows past its checkpoint are still there"
    assert rows[:len(kept)] == kept and not [r for r in rows[len(kept):] if r in lost] and len(rows) > len(kept)
    for task in ("s", "c"):                                 # TensorBoard tells the same history
        assert board_episodes(run_dir, task) == csv_episodes(rows, task), task


def signal_at(sig, where, wrapper="lambda *a, **k: ({kill}, f(*a, **k))[1]"):
    """A patch (start_training's) that sends `sig` to the trainer itself as `where` (module.name) is called, saying
    when on stderr: 'signal sent at TIME'."""
    kill = f"(print('signal sent at', __import__('time').time(), file=sys.stderr, flush=True), os.kill(os.getpid(), " \
           f"{int(sig)}))"
    module, _, name = where.rpartition(".")
    once = f"(sent or (sent.append(1), {kill}))"                   # the first call only: no second signal
    return f"import torch; sent = []; f = {where}; {module}.{name} = " + wrapper.format(kill=once)


def ended_within(err, seconds):
    """Whether the process whose stderr is `err` ended (now) within `seconds` of the signal it said it sent."""
    return time.time() - float(re.search(r"signal sent at ([0-9.]+)", err).group(1)) < seconds


START_UP = {   # a moment of a command's start-up -> what is patched to send the signal there
    "while parsing": "msc_a3c.parse_args", "before the folder exists": "msc_a3c.make_config",
    "after config.json": "msc_a3c.compiled_path", "while the networks compile": "msc_a3c.local_network",
    "while torch compiles": "torch.jit.script", "while games start": "msc_a3c.DoomTask.__init__"}


@pytest.mark.parametrize("moment, sig", [
    ("while parsing", signal.SIGINT), ("before the folder exists", signal.SIGTERM),
    ("after config.json", signal.SIGTERM), ("after config.json", signal.SIGKILL),
    ("while the networks compile", signal.SIGTERM), ("while the networks compile", signal.SIGKILL),
    ("while torch compiles", signal.SIGINT), ("while torch compiles", signal.SIGTERM),
    ("while games start", signal.SIGINT), ("before the first checkpoint", signal.SIGKILL)])
def test_a_stop_at_any_moment_of_start_up_leaves_no_folder_or_one_that_resumes(tmp_path, moment, sig):
    """Ends within 10 s with 128 + n (or dies of SIGKILL), its TorchScript path kept: a signal is not an exception
    that an `except` in the code it lands in (torch's compiler, say) could eat."""
    run_dir = tmp_path / "early"
    patch = "" if moment == "before the first checkpoint" else signal_at(sig, START_UP[moment])
    proc = start_training(run_dir, threads="1", tasks=("s", "none"), patch=patch, extra=["--tensorboard"],
                          wait=moment == "before the first checkpoint")
    if moment == "before the first checkpoint":
        assert not (run_dir / "checkpoint.pt").exists()
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=left(60))
    assert proc.returncode == (-sig if sig == signal.SIGKILL else 128 + sig), err
    assert "Traceback" not in err and "eager" not in out, (out, err)
    if patch and sig != signal.SIGKILL:
        assert ended_within(err, 10), err
    if moment in ("while parsing", "before the folder exists"):
        assert not run_dir.exists()
        return
    stopped = torch.load(run_dir / "checkpoint.pt", weights_only=True) if (run_dir / "checkpoint.pt").exists() else None
    again = cli("--target", "s", "--subtasks", "none", "--threads", "1", "--run-dir", str(run_dir), timeout=60)
    assert again.returncode == 2 and "--resume it" in again.stderr, again.stderr       # the advice it gives
    steps = 40 + (stopped["counters"]["T"] if stopped else 0)
    result = cli("--resume", str(run_dir), "--steps", str(steps), timeout=120)         # works
    assert result.returncode == 0, result.stderr
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    # from the checkpoint of a stopped start, or from T = 0 as if never stopped
    assert state["counters"]["T"] > steps and state["config"]["resumes"] == (stopped is not None)
    rows = list(csv.DictReader(open(run_dir / "episodes.csv")))
    assert all(int(r["T"]) <= state["counters"]["T"] for r in rows) and board_episodes(run_dir, "s") == \
        csv_episodes(rows, "s")


def test_a_checkpoint_that_cannot_be_written_says_why_and_keeps_the_last_good_one(tmp_path, small_run,
                                                                                  monkeypatch, capsys):
    run_dir = copy_of(small_run, tmp_path)
    path = os.path.join(run_dir, "checkpoint.pt")
    good = open(path, "rb").read()
    os.symlink("/dev/full", path + ".tmp")       # a full disk: every write there fails with ENOSPC
    monkeypatch.setattr(msc, "training_games", lambda config: CueEnv)
    assert msc.main(["--resume", run_dir, "--steps", "300"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"msc_a3c.py: error: checkpoint not written in {run_dir}: No space left on device; "
                   f"the last good one is kept"], err
    assert open(path, "rb").read() == good and not os.path.lexists(path + ".tmp")
    # on the timer: one line, and the run goes on to write its last checkpoint
    os.symlink("/dev/full", path + ".tmp")
    monkeypatch.setattr(msc, "CHECKPOINT_SECONDS", 0.0)
    assert msc.main(["--resume", run_dir, "--steps", "300"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"msc_a3c.py: error: checkpoint not written in {run_dir}: No space left on device; the last good "
                   f"one is kept"], err
    assert torch.load(path, weights_only=True)["counters"]["c"] > 300


def shared_memory_of(engines):
    """The /dev/shm files of these engines: ViZDoom's shared memory and two message queues per engine, named
    after the +viz_instance_id of its command line."""
    files = []
    for pid in engines:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            words = f.read().split(b"\0")
        instance_id = words[words.index(b"+viz_instance_id") + 1].decode()
        files += [f"/dev/shm/ViZDoom{kind}{instance_id}" for kind in ("SM", "MQCtr", "MQDoom")]
    return files


HARD_DEATH = {"SIGKILL": lambda proc: proc.send_signal(signal.SIGKILL),
              "segfault": lambda proc: proc.send_signal(signal.SIGSEGV),   # Python's default: die at once
              "os._exit": lambda proc: proc.send_signal(signal.SIGUSR1)}      # the trainer calls os._exit


@pytest.mark.parametrize("command, death", [("train", "SIGKILL"), ("train", "segfault"), ("train", "os._exit"),
                                            ("eval", "SIGKILL"), ("benchmark", "SIGKILL")])
def test_no_engine_or_shared_memory_outlives_a_hard_death(tmp_path, command, death):
    args = {"train": ["--target", "s", "--subtasks", "none", "--threads", "2", "--steps", "100000000",
                      "--run-dir", str(tmp_path / "run")],
            "eval": ["--eval", os.path.join(HERE, "results", "paper", "runs", "battle+none-seed1", "agent.pt"),
                     "--episodes", "1000", "--threads", "2", "--out", str(tmp_path / "table.csv")],
            "benchmark": ["--target", "s", "--subtasks", "none", "--threads", "2", "--benchmark", "60"]}[command]
    # The command line, which says on stderr as each engine starts; SIGUSR1: a crash of the trainer's own making.
    argv = [sys.executable, "-c", "import os, signal, sys; sys.path.insert(0, sys.argv[1]); "
            "import msc_a3c; signal.signal(signal.SIGUSR1, lambda *_: os._exit(3)); start = msc_a3c.DoomTask.start; "
            "msc_a3c.DoomTask.start = lambda *a: (os.write(2, b'game starting\\n'), start(*a))[1]; "
            "sys.argv = sys.argv[1:]; msc_a3c.main()", HERE, *args]
    bystander = battle_game()                 # another program's engine: it must be left alone
    bystanders = engine_pids(os.getpid())
    proc = None
    try:
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        started, lines = read_until(proc.stderr, "game starting", 30, times=2)
        assert started, "".join(lines)
        until, engines, files = time.time() + left(20), [], []   # the death comes within milliseconds of the
        while len(engines) < 2 and time.time() < until:               # engines' birth, in their start
            with contextlib.suppress(ValueError, OSError):            # an engine in its exec: no command line yet
                found = engine_pids(proc.pid)
                files, engines = shared_memory_of(found), found
            time.sleep(0.001)
        assert len(engines) >= 2 and all(os.path.exists(f) for f in files if "/ViZDoomMQ" in f), (engines, files)
        # each engine's two message queues exist at its birth; its shared memory comes later, in its start
        HARD_DEATH[death](proc)
        proc.wait(left(30))
        died = time.time()
        assert proc.returncode == {"SIGKILL": -9, "segfault": -11, "os._exit": 3}[death]
        assert not surviving(engines, wait=10.0), "an engine outlived its trainer"
        while any(os.path.exists(f) for f in files) and time.time() - died < 10:
            time.sleep(0.1)
        assert not [f for f in files if os.path.exists(f)], "shared memory outlived the trainer"
        assert surviving(bystanders, wait=0) == bystanders and all(os.path.exists(f)
                                                                    for f in shared_memory_of(bystanders))
    finally:
        if proc is not None and proc.poll() is None:   # a failed check: leave no trainer behind
            proc.kill()
            proc.wait(left(30))
        bystander.close()


# ---------------------------------------------------------------------------
# The Battle map
# ---------------------------------------------------------------------------
def battle_game(labels=False):
    game = vizdoom.DoomGame()
    game.load_config(os.path.join(HERE, "scenarios", "battle.cfg"))
    game.set_doom_scenario_path(os.path.join(HERE, "scenarios", "battle.wad"))
    game.set_screen_resolution(vizdoom.ScreenResolution.RES_160X120)
    game.set_window_visible(False)
    game.set_labels_buffer_enabled(labels)
    game.set_objects_info_enabled(True)
    game.set_seed(7)
    game.init()
    return game


def test_battle_wad_regenerates_byte_for_byte():
    data, picture = make_battle.build()
    assert data == open(os.path.join(HERE, "scenarios", "battle.wad"), "rb").read()
    assert picture == open(os.path.join(HERE, "scenarios", "battle.svg")).read()
    assert make_battle.build(seed=5)[0] != data


def test_battle_maze_size_and_connectivity():
    open_, starts, imps, spots = make_battle.layout()
    total = make_battle.grid_lines()[-1]
    assert 1700 <= total <= 1900
    size = len(open_)
    seen, todo = {(1, 1)}, [(1, 1)]                                 # flood fill over open blocks
    while todo:
        r, c = todo.pop()
        for nb in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= nb[0] < size and 0 <= nb[1] < size and open_[nb[0]][nb[1]] and nb not in seen:
                seen.add(nb)
                todo.append(nb)
    assert len(seen) == sum(map(sum, open_))                          # every cell reachable
    dead_ends = sum(1 for y in range(make_battle.CELLS) for x in range(make_battle.CELLS)
                    if sum(open_[2 * y + 1 + dy][2 * x + 1 + dx] for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))) == 1)
    assert dead_ends >= 3
    assert len({(x, y) for x, y, _ in starts}) == make_battle.N_MAPS


def test_battle_random_starts_damage_and_items():
    env = msc.DoomTask("battle", seed=11)
    game = env.game
    positions = set()
    for _ in range(6):
        env.reset()
        positions.add((game.get_game_variable(vizdoom.GameVariable.POSITION_X),
                       game.get_game_variable(vizdoom.GameVariable.POSITION_Y)))
    assert len(positions) >= 3
    env.close()
    game = battle_game()
    rng = np.random.default_rng(0)
    buttons = np.eye(6, dtype=int).tolist()
    game.new_episode()
    damage, seen_items = 0.0, 0
    for _ in range(1500):                                             # 1500 random steps = 6000 tics
        if game.is_episode_finished():
            damage += 100
            game.new_episode()
        game.make_action(buttons[rng.integers(6)], msc.FRAME_SKIP)
        state = game.get_state()
        if state is not None:
            seen_items = max(seen_items, sum(o.name in ("BattleMedikit", "BattleClip") for o in state.objects))
    damage += game.get_game_variable(vizdoom.GameVariable.DAMAGE_TAKEN)
    game.close()
    assert damage > 20 and seen_items >= 5


def test_battle_scripted_aim_kills_more_than_the_starting_imps_and_timeout():
    game = battle_game(labels=True)
    buttons = np.eye(6, dtype=int).tolist()
    game.new_episode()
    game.send_game_command("god")                                    # nothing ends this episode but the timeout
    steps = 0
    while not game.is_episode_finished():
        state = game.get_state()
        action = 1                                                    # turn left until an Imp is in view
        imps = [l for l in state.labels if l.object_name == "BattleImp"]
        if imps:
            centre = min((l.x + l.width / 2 for l in imps), key=lambda x: abs(x - 80))
            action = 5 if abs(centre - 80) < 8 else (1 if centre < 80 else 2)
        game.make_action(buttons[action], msc.FRAME_SKIP)
        steps += 1
    kills = game.get_game_variable(vizdoom.GameVariable.KILLCOUNT)
    game.close()
    assert steps == 10500 // msc.FRAME_SKIP
    assert kills > make_battle.N_IMPS, kills


def test_a_game_plays_on_a_new_engine_every_engine_episodes_episodes(monkeypatch):
    """An engine's memory grows with its episodes (0.28 MB a thousand, results/robustness.md): DoomTask starts a new
    one every ENGINE_EPISODES, the old one closed, and the episodes go on."""
    monkeypatch.setattr(msc, "ENGINE_EPISODES", 3)
    game = msc.DoomTask("s", 1)
    engines = [engine_pids(os.getpid())]                             # ps's view, not the code's own
    try:
        for episode in range(1, 8):
            frame = game.reset()
            reward, done, _ = game.step(0)
            assert frame.shape == (msc.HEIGHT, msc.WIDTH) and not done
            if surviving(engines[-1], wait=0) != engines[-1]:
                engines.append(engine_pids(os.getpid()))
        assert [len(e) for e in engines] == [1, 1, 1] and len({e[0] for e in engines}) == 3, engines   # 3rd, 6th
        assert not surviving([e[0] for e in engines[:-1]]), "a replaced engine still runs"
    finally:
        game.close()


def test_medkit_bonus_pays_each_health_rise_on_top_of_the_maps_reward():
    picked_by_random_play(msc.DoomTask("c", 5, medkit_bonus=100), 100, "medkits", (vizdoom.GameVariable.HEALTH,))


def picked_by_random_play(game, bonus, measure, variables):
    """Random play on health_gathering's map until two pickups: each step where one of `variables` rose pays
    `bonus` on top of the map's reward, and `measure` counts those steps."""
    rng = np.random.default_rng(5)
    rises = steps = 0
    while rises < 2 and steps < 3000:                # random play until two medkits are picked
        game.reset()
        levels, done, in_episode = [game.game.get_game_variable(v) for v in variables], False, 0
        while not done:
            reward, done, _ = game.step(int(rng.integers(3)))
            steps += 1
            now = [game.game.get_game_variable(v) for v in variables]
            rose = int(any(a > b for a, b in zip(now, levels)))
            in_episode += rose
            if not done:                             # the map pays +1 a tic alive: 4 a step
                assert reward == 4 + bonus * rose, (reward, rose)
            else:                                    # up to 4 tics alive, then -100 for dying
                assert -100 <= reward - bonus * rose <= 4, (reward, rose)
            levels = now
        assert game.measures()[measure] == in_episode
        rises += in_episode
    game.close()
    assert rises >= 2


def test_a_run_made_in_another_clone_finds_its_cfg_in_scenarios_by_its_digest(capsys):
    shipped = os.path.join(HERE, "scenarios", "s.cfg")
    definition = msc.define_task("my_shoot", shipped, 0.01)
    del msc.TASKS["my_shoot"]
    elsewhere = dict(definition, cfg="/another/clone/scenarios/s.cfg")    # no such file here
    try:
        msc.restore_tasks({"task_defs": {"my_shoot": elsewhere}})
        assert msc.TASKS["my_shoot"]["cfg"] == os.path.abspath(shipped)
        msc.restore_tasks({"task_defs": {"my_shoot": elsewhere}})          # a second checkpoint of that run
    finally:
        msc.TASKS.pop("my_shoot", None)
    with pytest.raises(msc.Exit) as exit_:                               # other bytes: refused
        msc.restore_tasks({"task_defs": {"my_shoot": dict(elsewhere, cfg_sha256="0" * 64)}})
    msc.TASKS.pop("my_shoot", None)
    assert exit_.value.args[1] == 2 and "changed since the run defined task 'my_shoot'" in exit_.value.args[0]


def test_a_defined_task_with_pickups_counts_and_pays_each_rise_of_health_or_bullets():
    cfg = os.path.join(vizdoom.scenarios_path, "health_gathering.cfg")    # medkits only: health rises
    definition = msc.parse_task_options([f"hg_pickups={cfg}:0.01:pickups=50"])["hg_pickups"]
    assert definition["pickups"] == 50.0 and definition["scale"] == 0.01
    try:                                         # items are the pickups, not ITEMCOUNT (0 here)
        picked_by_random_play(msc.DoomTask("hg_pickups", 5), 50, "items",
                              (vizdoom.GameVariable.HEALTH, vizdoom.GameVariable.AMMO2))
    finally:
        del msc.TASKS["hg_pickups"]


class ScriptedGame:
    """A stand-in for DoomGame that plays back health and bullets, to test counting on a rise of either."""
    def __init__(self, levels):
        self.levels, self.t = levels, 0

    def make_action(self, buttons, tics):
        self.t += 1
        return 0.0

    def get_game_variable(self, variable):
        return self.levels[self.t][0 if variable == vizdoom.GameVariable.HEALTH else 1]

    def is_episode_finished(self):
        return self.t == len(self.levels) - 1

    def get_state(self):
        return types.SimpleNamespace(screen_buffer=np.zeros((120, 160), np.uint8))


def test_pickups_count_one_a_step_when_health_or_bullets_rise():
    game = msc.DoomTask.__new__(msc.DoomTask)
    game.rising = [vizdoom.GameVariable.HEALTH, vizdoom.GameVariable.AMMO2]
    game.pickup_reward, game.pickups, game.buttons = 0.5, 0, [[1]]
    #              start     hurt      clip      medkit    both      shot      none
    levels = [(100, 40), (80, 40), (80, 50), (95, 50), (100, 60), (100, 59), (100, 59)]
    game.game, game.levels = ScriptedGame(levels), list(levels[0])
    paid = [game.step(0)[0] for _ in range(len(levels) - 1)]
    assert paid == [0.0, 0.5, 0.5, 0.5, 0.0, 0.0] and game.pickups == 3


def test_task_cfgs_match_the_task_table():
    for task, spec in msc.TASKS.items():
        text = open(os.path.join(HERE, "scenarios", spec["cfg"])).read()
        buttons = text.split("available_buttons")[1].split("{")[1].split("}")[0].split()
        assert len(buttons) == spec["n_actions"], task
        assert buttons[:3] == ["MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"]
        timeout = int(text.split("episode_timeout =")[1].split()[0])
        assert timeout == (2100 if task == "s" else 10500)
    assert msc.TASKS["s"]["n_actions"] == 6 and msc.TASKS["c"]["n_actions"] == 3


# ---------------------------------------------------------------------------
# results/paper/report.py: the statistics behind Table 1's verdicts
# ---------------------------------------------------------------------------
def test_report_statistics_match_tables_and_a_hand_computation():
    sys.path.insert(0, os.path.join(HERE, "results", "paper"))
    import report
    # Student's t quantiles from printed tables: df 1, 4, 30
    assert report.t_quantile(0.975, 1) == pytest.approx(12.706, abs=1e-3)
    assert report.t_quantile(0.975, 4) == pytest.approx(2.776, abs=1e-3)
    assert report.t_quantile(0.975, 30) == pytest.approx(2.042, abs=1e-3)
    assert report.t_cdf(1e6, 3) == pytest.approx(1.0, abs=1e-9) and report.t_cdf(-2.0, 5) == pytest.approx(1 - 0.94903, abs=1e-5)
    # Welch by hand: a = (1, 2, 3), b = (2, 3, 4, 5): se^2 = 1/3 + 5/12 = 0.75, df = 0.5625 / 0.113426 = 4.959
    diff, (low, high), p = report.welch([1, 2, 3], [2, 3, 4, 5])
    half = report.t_quantile(0.975, 0.5625 / ((1 / 3) ** 2 / 2 + (5 / 12) ** 2 / 3)) * math.sqrt(0.75)
    assert diff == -1.5 and (low, high) == pytest.approx((-1.5 - half, -1.5 + half))
    assert half == pytest.approx(2.2317, abs=2e-3) and p == pytest.approx(0.144, abs=2e-3)
    # logs ln2 x (1, 2, 3) against ln2 x (0, 1, 2): difference ln2, se ln2 sqrt(2/3), df 4, t 2.7764
    ratio, geometric, interval, p = report.ratio_interval([2, 4, 8], [1, 2, 4])
    half = 2.7764 * math.sqrt(2 / 3)
    assert ratio == 2 and geometric == pytest.approx(2) and interval == pytest.approx((2 ** (1 - half), 2 ** (1 + half)), rel=1e-3)
    assert report.verdict((1.2, 3.0), 1.59).startswith("reproduced in direction")
    assert report.verdict((0.3, 1.4), 1.59) == "not distinguished from 1; below the paper's size (1.59)"
    assert report.ratio_interval([1, 2], [0, 3])[2] is None       # a seed value <= 0: no log interval
    # the budget rule: fourth fifths 10 and 8 (mean 9), last 10.5 and 9 (mean 9.75): 9.75 / 9 = 1.0833, flat
    ratio, flat = report.stopped_improving([[1, 2, 3, 10, 10.5], [1, 2, 3, 8, 9]])
    assert ratio == pytest.approx(1.08333, abs=1e-5) and flat
    assert report.stopped_improving([[1, 2, 3, 4, 5]]) == (pytest.approx(1.25), False)


def test_report_table1_of_a_target_without_items(tmp_path, capsys):
    sys.path.insert(0, os.path.join(HERE, "results", "paper"))
    import report
    # Navigate and Shoot counts kills only: its eval.csv has no items columns
    kinds = {}
    for name, frags in (("s+none", (2, 4)), ("s+c", (4, 8))):
        for seed, frag in enumerate(frags, 1):
            path = tmp_path / f"{name}-seed{seed}"
            path.mkdir()
            (path / "config.json").write_text(json.dumps({"thresholds": {"s": 1000}}))
            (path / "row.txt").write_text("commit abc1234\n")
            (path / "eval.csv").write_text("episodes,kills_mean,kills_std\n4,%d,2.0\n" % frag)
            kinds.setdefault(name, []).append((seed, str(path)))
    report.table1(kinds, target="s")
    out = capsys.readouterr().out
    assert "s+none, over seeds" in out and "Items" not in out.split("ratio to")[1]
    # logs ln2 x (2, 3) against ln2 x (1, 2): difference ln2, se ln2 / sqrt 2, df 2, t 4.3027; p = 1 - 1/sqrt 2
    half = 4.3027 / math.sqrt(2)
    line = next(row for row in out.splitlines() if row.startswith("  s+c Frag"))
    assert f"2.00 (geometric 2.00 [{2 ** (1 - half):.2f}, {2 ** (1 + half):.2f}] p = 0.29)" in line
    assert "not distinguished from 1" in line


# ---------------------------------------------------------------------------
# experiments.sh: the grid as rows that any runner (SLURM, xargs) can run
# ---------------------------------------------------------------------------
@pytest.fixture
def project(tmp_path):
    """A copy of experiments.sh and msc_a3c.py, scenarios/ and results/ linked: the script runs its trainers in its
    own folder (cd), so that their engines' _vizdoom/ lands there, not in the project's."""
    copy = tmp_path / "project"
    copy.mkdir()
    for name in ("experiments.sh", "msc_a3c.py"):
        shutil.copy(os.path.join(HERE, name), copy / name)
    for name in ("scenarios", "results"):
        os.symlink(os.path.join(HERE, name), copy / name)
    return copy


def experiments(project, *args, env=None, timeout=140):
    """bash experiments.sh ARGS (the project's copy) with this Python first on PATH (the script calls `python`)."""
    env = dict(os.environ, PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"], **(env or {}))
    return subprocess.run(["bash", str(project / "experiments.sh"), *args], capture_output=True, text=True,
                          env=env, timeout=left(timeout))


def test_experiments_list_prints_a_command_a_row_and_bad_input_exits_2_before_any_work(tmp_path, project):
    settings = {"OUT": str(tmp_path / "rows"), "GRID": "s:none:2000:1,2 c:none:300", "SEEDS": "1 2 3"}
    result = experiments(project, "--list", env=settings)
    lines = result.stdout.splitlines()
    assert result.returncode == 0 and len(lines) == 5, result.stdout + result.stderr   # 2 + 3 seeds
    for k, line in enumerate(lines):
        assert line.startswith(f"cd {project} && OUT=") and line.endswith(f"bash experiments.sh --row {k}"), line
        assert "GRID=s:none:2000:1\\,2\\ c:none:300" in line and "THREADS=''" in line
    for args, grid, words in [(["--row", "5"], settings["GRID"], "out of range: the grid has 5 rows (0 to 4)"),
                              (["--row", "x"], settings["GRID"], "takes a row number"),
                              (["--row"], settings["GRID"], "takes one row number"),
                              (["--row", "0"], "s:none", "GRID row 's:none' is not"),
                              (["--row", "0"], "s:none:ten", "GRID row 's:none:ten' is not"),
                              (["--list"], "s:none:100:1,x", "is not"),
                              (["--rows"], settings["GRID"], "unknown argument")]:
        result = experiments(project, *args, env=dict(settings, GRID=grid))
        assert result.returncode == 2 and len(result.stderr.splitlines()) == 1 and words in result.stderr, \
            (args, grid, result.stderr)
        assert not (tmp_path / "rows").exists()
    for jobs in ("0", "2x"):                              # rows at once: a positive integer
        result = experiments(project, env=dict(settings, JOBS=jobs))
        assert result.returncode == 2 and result.stderr == f"experiments.sh: JOBS must be a positive integer, not '{jobs}'\n"
        assert not (tmp_path / "rows").exists()


def test_a_row_runs_from_its_listed_command_once_and_a_second_runner_is_refused(tmp_path, project):
    import fcntl
    settings = {"OUT": str(tmp_path / "rows"), "GRID": "s:none:300:1", "THREADS": "2", "EVALUATE": "s", "EPISODES": "2"}
    command = experiments(project, "--list", env=settings).stdout.splitlines()[0]
    run = lambda: subprocess.run(["bash", "-c", command], capture_output=True, text=True, timeout=left(140),  # noqa: E731
                                 env=dict(os.environ, PATH=os.path.dirname(sys.executable) + os.pathsep
                                          + os.environ["PATH"]))
    row = tmp_path / "rows" / "s+none-seed1"
    (tmp_path / "rows").mkdir()
    with open(tmp_path / "rows" / "s+none-seed1.lock", "w") as lock:   # another runner holds the row
        fcntl.flock(lock, fcntl.LOCK_EX)
        busy = run()
    assert busy.returncode == 3 and "being run by another runner" in busy.stdout and not row.exists(), busy
    first = run()                                       # its lock was dropped with its holder
    assert first.returncode == 0 and (row / "row.txt").is_file(), first.stdout + first.stderr
    assert (tmp_path / "rows" / "s+none-seed1.log").is_file() and (row / "episodes.csv.gz").is_file()
    assert "T_s" in (row / "row.txt").read_text() and not (row / "checkpoint.pt").exists()
    assert sorted(os.listdir(row)) == ["agent.pt", "config.json", "episodes.csv.gz", "eval.csv", "eval.episodes.csv",
                                       "eval.txt", "row.txt"]
    # an EVALUATE target's row is evaluated: EPISODES episodes of its agent, with EVAL_SEED's default 100
    evaluation = next(csv.DictReader(open(row / "eval.csv")))
    T = int(dict(line.split(" ", 1) for line in (row / "row.txt").read_text().splitlines())["agent_steps"])
    assert evaluation["episodes"] == "2" and evaluation["steps"] == str(T) and evaluation["checkpoint"] == str(row / "agent.pt")
    assert [e["seed"] for e in csv.DictReader(open(row / "eval.episodes.csv"))] == [
        str(np.random.SeedSequence([100, k]).generate_state(1)[0]) for k in (0, 1)]
    before = (row / "row.txt").stat().st_mtime_ns
    again = run()                                       # finished: nothing is done the second time
    assert again.returncode == 0 and "msc_a3c.py" not in again.stdout and (row / "row.txt").stat().st_mtime_ns == before
    assert sorted(os.listdir(tmp_path / "rows")) == ["s+none-seed1", "s+none-seed1.lock", "s+none-seed1.log"]
    # a row stopped before its first checkpoint (its folder holds config.json alone) resumes from T = 0
    stopped = tmp_path / "stopped" / "s+none-seed1"
    config = msc.make_config(msc.parse_args(["--target", "s", "--subtasks", "none", "--steps", "300", "--seed", "1",
                                             "--threads", "2", "--run-dir", str(stopped)]))
    stopped.mkdir(parents=True)
    (stopped / "config.json").write_text(json.dumps(config, indent=2))
    resumed = experiments(project, "--row", "0", env=dict(settings, OUT=str(tmp_path / "stopped")))
    assert resumed.returncode == 0 and f"--resume {stopped} --steps 300" in resumed.stdout, resumed.stdout
    assert (stopped / "row.txt").is_file() and json.loads((stopped / "config.json").read_text())["resumes"] == 0


@pytest.mark.skipif(not all(shutil.which(t) for t in ("sbatch", "sinfo", "slurmctld", "slurmd", "munged"))
                    or os.geteuid() != 0, reason="needs SLURM (slurmctld, slurmd, munge) and root")
def test_slurm_runs_a_two_row_array_to_finished_rows(tmp_path):
    result = subprocess.run(["bash", os.path.join(HERE, "results", "paper", "slurm_selftest.sh"), str(tmp_path / "slurm")],
                            capture_output=True, text=True, timeout=left(140),
                            env=dict(os.environ, PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]))
    assert result.returncode == 0 and "finished rows: 2 of 2" in result.stdout, result.stdout + result.stderr
    assert "slurm_selftest.sh: passed" in result.stdout


def test_tensorboard_curves_are_the_episodes_and_status_lines_and_a_resume_goes_on_without_repeats(tmp_path,
                                                                                                 monkeypatch):
    EventAccumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator").EventAccumulator
    monkeypatch.setattr(msc, "STATUS_SECONDS", msc.TICK_SECONDS)   # a line each tick: several in each part's second
    monkeypatch.setattr(msc, "training_games", lambda config: CueEnv)
    run_dir = tmp_path / "board"
    assert msc.main(["--target", "c", "--subtasks", "s", "--threads", "2", "--steps", "300", "--tensorboard",
                     "--run-dir", str(run_dir)]) == 0
    first = torch.load(run_dir / "checkpoint.pt", weights_only=True)["counters"]
    from torch.utils.tensorboard import SummaryWriter
    with SummaryWriter(run_dir / "tensorboard" / "task-c") as crashed:   # what a trainer killed after its
        crashed.add_scalar("reward", 999.0, first["c"] + 5)              # checkpoint would have written
    assert msc.main(["--resume", str(run_dir), "--steps", "600"]) == 0    # the same curves, on

    def scalars(name, tag):
        board = EventAccumulator(str(run_dir / "tensorboard" / name))
        board.Reload()
        return [(e.step, e.value) for e in board.Scalars(tag)]

    rows = list(csv.DictReader(open(run_dir / "episodes.csv")))
    for task in ("c", "s"):                      # every episode at its T_i: the rewards of episodes.csv, once each
        mine = [r for r in rows if r["task"] == task]
        assert len(mine) > 40 and [s for s, _ in scalars(f"task-{task}", "reward")] == [int(r["T_i"]) for r in mine]
        assert [v for _, v in scalars(f"task-{task}", "reward")] == pytest.approx([float(r["reward"]) for r in mine])
        assert [v for _, v in scalars(f"task-{task}", "length")] == [8.0] * len(mine)
        for measure in msc.TASKS[task]["measures"]:   # c: health and medkits; s: kills
            assert [v for _, v in scalars(f"task-{task}", measure)] == [float(r[measure]) for r in mine]
    speed = scalars("run", "agent steps per s")
    steps = [s for s, _ in speed]
    assert len(speed) >= 2 and steps == sorted(steps) and speed[0][1] > 0   # 0 steps/s: a tick as the workers left
    assert all((v > 0) == (step > before) for (before, _), (step, v) in zip(speed, speed[1:]))
    config = json.load(open(run_dir / "config.json"))
    before = [(step, value) for step, value in scalars("run", "learning rate/perception") if step <= first["T"]]
    assert before and all(value == pytest.approx(max(1e-4, 1e-3 - 9e-4 * step / 600)) for step, value in before)
    assert all(0.9999e-4 <= v <= 1e-2 for name in ("c", "s") for _, v in scalars("run", f"learning rate/{name}"))
    assert config["tensorboard"] is True and config["resumes"] == 1


def test_tensorboard_without_the_package_is_one_line_before_any_game(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)        # as if it were not installed
    code = msc.main(["--target", "s", "--subtasks", "none", "--tensorboard", "--run-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err == "msc_a3c.py: error: --tensorboard needs tensorboard: pip install tensorboard"
    assert not (tmp_path / "r").exists()
