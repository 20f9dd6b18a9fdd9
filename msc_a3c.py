"""Master-Slave Curriculum A3C: a one-file reference implementation of

    "Master-Slave Curriculum Design for Reinforcement Learning" (Wu, Zhang and Song, IJCAI 2018).

A master agent (the target task) and slave agents (subtasks with action spaces of their own) are
trained at once by asynchronous advantage actor-critic (A3C) threads that share one perception
network (a four-layer CNN and an LSTM), each task keeping its own decision network.

Part I, from here to the line "# Part II", is the paper: its settings, eq. (1)-(6), Figure 2's
network, the shared RMSProp and learning rates of 3.4, and Algorithm 1, in the paper's order. An
equation's number is at the line that computes it; an erratum or a deviation is said in one sentence
at the line it concerns ("measured": results/deviations.md has the numbers). Part II is the
machinery that runs the method for real (games, threads, faults, checkpoints, evaluation, figures,
benchmark, command line); Part I names nothing defined there and gets what it needs (the run's
shared state, a game) as arguments.

    python msc_a3c.py --target battle --subtasks c,cn,s      # train (Algorithm 1)
    python msc_a3c.py --eval RUN/checkpoint.pt --episodes 100 # evaluate (4.5)
"""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one intra-op thread per worker thread (set before torch loads)

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# ---------------------------------------------------------------------------
# Settings (4.1 unless said otherwise)
# ---------------------------------------------------------------------------
GAMMA = 0.99            # discount factor
RMS_ALPHA = 0.99        # RMSProp decay, eq. (5) (the paper calls it momentum)
RMS_EPS = 0.1           # RMSProp epsilon (the paper's "exploration rate"), inside the square root of eq. (6)
BETA = 0.01             # entropy regularisation strength, eq. (2)
N_THREADS = 16
T_MAX = 20              # agent steps per rollout
FRAME_SKIP = 4          # m: game frames (tics) per agent step; an update every 80 frames
LR_LOW, LR_HIGH = 1e-4, 1e-2   # 3.4: initial rates drawn from LogUniform(1e-4, 1e-2) with --lr-sample
LR_PERCEPTION = 1e-3    # deviation: a fixed initial eta^p by default, the draw's geometric middle (measured)
LR_HEADS = 1e-2         # deviation: a fixed initial eta_i^d for every head, the draw's top (measured)
LR_FINAL = 1e-4         # 3.4: every rate is annealed to 1e-4 (linearly: the paper does not say how)
DEFAULT_STEPS = 10_000_000     # the master's Threshold when --steps is not given (the paper gives none)

FRAME_STACK = 4         # 3.3: the input is the last four frames
HEIGHT = WIDTH = 40     # deviation: the paper gives no input size; 40x40 grey, pooled from the screen (measured)
CONV_CHANNELS = 32      # the paper gives no layer sizes: 3x3 kernels, stride 2, ELU
LSTM_SIZE = 256         # likewise a choice
GRAD_CLIP = 40.0        # deviation: a rollout's gradient is scaled to a global norm of at most 40

# ---------------------------------------------------------------------------
# 3.1 Preliminaries: A3C
# ---------------------------------------------------------------------------
def n_step_returns(rewards, bootstrap, gamma=GAMMA):
    """Eq. (1) for every step of a rollout, computed backwards as in Algorithm 1."""
    returns = np.empty(len(rewards), dtype=np.float32)
    R = float(bootstrap)             # 0 for a terminal state, else V(s_t)
    for i in range(len(rewards) - 1, -1, -1):
        R = rewards[i] + gamma * R   # Algorithm 1: R <- r_i + gamma R
        returns[i] = R
    return returns


def a3c_loss(logits, values, actions, returns, beta=BETA):
    """A loss whose gradient descent is the ascent of eq. (2)-(3) and the descent of eq. (4), summed over a rollout."""
    log_pi = F.log_softmax(logits, dim=1)
    entropy = -(log_pi.exp() * log_pi).sum(1)                          # H(pi(s_t))
    advantage = returns - values.detach()                              # R_t - V(s_t), a constant for the actor
    log_pi_a = log_pi.gather(1, actions[:, None])[:, 0]                # log pi(a_t | s_t)
    # Eq. (2)-(3), negated for descent. Erratum: eq. (3) leaves beta's term outside eta; here eta scales both.
    policy_loss = -(log_pi_a * advantage).sum() - beta * entropy.sum()
    # Erratum: eq. (4)'s "+ eta grad (R - V)^2" would climb the error; descended here. Deviation: the 1/2 halves
    # eq. (4)'s gradient, printed or as in Mnih et al.'s A3C (a common choice, not measured here).
    value_loss = 0.5 * (returns - values).pow(2).sum()
    return policy_loss + value_loss


# ---------------------------------------------------------------------------
# 3.2 Curriculum design: a target task and its subtasks
# ---------------------------------------------------------------------------
# The target Battle (kill monsters, pick up medkits and ammunition in a maze; 6 actions) decomposes
# into Collect Medkits (c: a square room, 3 actions), Collect Medkits and Navigate (cn: a maze, 3
# actions) and Shoot (s: one monster, 6 actions), each a ViZDoom scenario in scenarios/ (4.1). All
# Algorithm 1 asks of a task is its number of actions (the size of its head), its reward scale, and a
# game that starts an episode and plays an agent step; Part II plays them (DoomTask).
TARGET, SUBTASKS = "battle", ("c", "cn", "s")


# ---------------------------------------------------------------------------
# 3.3 Architecture design (Figure 2)
# ---------------------------------------------------------------------------
def standardise(frames):
    """uint8 frames (n, 4, H, W) as floats, each frame to zero mean and unit variance (its spread floored at one
    grey level, so that a flat frame stays flat)."""
    x = frames.float().flatten(2)
    # Deviation: the paper does not say how frames are scaled; per frame, brightness and contrast drop out
    # (measured). Written out rather than torch.std_mean for speed (the same values).
    x = x - x.mean(2, keepdim=True)
    std = (x.pow(2).sum(2, keepdim=True) / (x.shape[2] - 1)).sqrt_().clamp_(min=1.0)
    # Channels-last, for speed of the convolutions at a batch of one (the same values).
    return (x / std).view(frames.shape).contiguous(memory_format=torch.channels_last)


class MasterSlaveNet(nn.Module):
    """Figure 2: a shared perception network (a four-layer CNN, then an LSTM) and k decision networks."""

    def __init__(self, action_sizes):
        super().__init__()
        layers, channels, side = [], FRAME_STACK, HEIGHT
        for _ in range(4):
            layers += [nn.Conv2d(channels, CONV_CHANNELS, 3, stride=2, padding=1), nn.ELU()]
            channels, side = CONV_CHANNELS, (side + 1) // 2
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        self.lstm = nn.LSTM(CONV_CHANNELS * side * side, LSTM_SIZE)
        # One decision network per task: the policy's logits over the task's own actions, then the value.
        self.heads = nn.ModuleDict({task: nn.Linear(LSTM_SIZE, n + 1) for task, n in action_sizes.items()})
        self.initialise()

    @torch.no_grad()
    def initialise(self):
        """Deviation: orthogonal weights, zero biases (the paper is silent; measured): features keep their spread."""
        for conv in (m for m in self.cnn if isinstance(m, nn.Conv2d)):
            nn.init.orthogonal_(conv.weight, gain=math.sqrt(2))
            conv.bias.zero_()
        for weight in (self.lstm.weight_ih_l0, self.lstm.weight_hh_l0):
            for gate in weight.split(LSTM_SIZE):           # input, forget, cell and output gates, one by one
                nn.init.orthogonal_(gate)
        self.lstm.bias_ih_l0.zero_()
        self.lstm.bias_hh_l0.zero_()
        for head in self.heads.values():
            nn.init.orthogonal_(head.weight[:-1], gain=0.01)  # a near-uniform first policy
            nn.init.orthogonal_(head.weight[-1:], gain=1.0)   # the value row
            head.bias.zero_()

    def perception(self):
        """theta^p: the parameters of the CNN and the LSTM."""
        return list(self.cnn.parameters()) + list(self.lstm.parameters())

    def forward(self, frames, state, task):
        """A rollout's frames (n, 4, H, W) from the LSTM state (h, c) at its start -> the policy logits (n, actions)
        and values (n,) of `task`'s decision network, and the LSTM state after the last frame."""
        # cnn: (n, 288) features, the rollout as one unbatched sequence; h and c: (layers = 1, 256); out: (n, 256)
        out, state = self.lstm(self.cnn(standardise(frames)), state)
        out = self.heads[task](out)                                  # (n, actions + 1): the logits, then V
        return out[:, :-1], out[:, -1], state

    def act(self, frames, state, task, generator):
        """a_t ~ pi(. | s_t) for one stack (1, 4, H, W): only the playing task's head acts (3.3). forward's network
        through the LSTM's cell, for speed; Part II may play a compiled copy (both tested equal, test_msc.py)."""
        # lstm_cell: nn.LSTM's weights in its gate order (input, forget, cell, output); h, c: (batch = 1, 256)
        lstm = self.lstm
        h, c = torch.lstm_cell(self.cnn(standardise(frames)), state,
                               lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
        logits = self.heads[task](h)[:, :-1]
        return int(torch.multinomial(F.softmax(logits, 1), 1, generator=generator).item()), (h, c)


def zero_state():
    """The LSTM state (h, c) at the start of an episode."""
    return torch.zeros(1, LSTM_SIZE), torch.zeros(1, LSTM_SIZE)


# ---------------------------------------------------------------------------
# 3.4 Asynchronous learning strategy
# ---------------------------------------------------------------------------
def rmsprop_step(theta, g, d, lr, alpha, eps):
    """One non-centred RMSProp step on theta, in place, with its running mean of squares g."""
    g.mul_(alpha).addcmul_(d, d, value=1.0 - alpha)   # eq. (5)
    theta.addcdiv_(d, g.add(eps).sqrt_(), value=-lr)  # eq. (6)


class SharedRMSProp:
    """RMSProp of eq. (5)-(6) for one network (perception or a head): its g is shared by all threads, lock-free."""

    def __init__(self, theta, alpha=RMS_ALPHA, eps=RMS_EPS):
        self.theta, self.alpha, self.eps = theta, alpha, eps
        self.g = torch.zeros_like(theta)

    def step(self, d, lr):
        rmsprop_step(self.theta, self.g, d, lr, self.alpha, self.eps)


def anneal(counter, initial, start, end, final=LR_FINAL):
    """3.4: a rate annealed linearly from `initial` at counter `start` to `final` at `end`, then held."""
    progress = min(max((counter - start) / (end - start), 0.0), 1.0) if end > start else 1.0
    return initial + (final - initial) * progress


def log_uniform(rng, low=LR_LOW, high=LR_HIGH):
    """3.4: an initial learning rate from LogUniform(low, high)."""
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def assign_threads(target, subtasks, n_threads):
    """3.4: the master gets half the threads, the slaves share the rest as evenly as possible."""
    if not subtasks:
        return [target] * n_threads
    # Every slave keeps a thread: below 2 x subtasks threads the master gets less than half (4 threads, 3 subtasks: 1).
    n_master = min((n_threads + 1) // 2, n_threads - len(subtasks))
    rest = n_threads - n_master
    return [target] * n_master + [subtasks[j % len(subtasks)] for j in range(rest)]


def thresholds(target, threads, master_steps):
    """Threshold_i of Algorithm 1 (the paper sets none): the master's is --steps; a slave's scales with its threads,
    so that every thread plays about as many steps."""
    n_master = threads.count(target)
    return {task: master_steps * threads.count(task) // n_master for task in dict.fromkeys(threads)}


def schedules(config):
    """3.4's rates, as (initial, start, end) for anneal: eta^p with T over all thresholds, eta_i^d with T_i."""
    return {"perception": (config["lr_perception"], 0, sum(config["thresholds"].values())),
            **{t: (config["lr_heads"][t], 0, config["thresholds"][t]) for t in config["tasks"]}}


# ---------------------------------------------------------------------------
# Algorithm 1: Master-Slave Curriculum Learning (one actor-learner thread)
# ---------------------------------------------------------------------------
def actor_learner(run, thread_id, task, game, generator):
    """One asynchronous actor-learner of Algorithm 1: plays `task` in `game` until T_i passes Threshold_i."""
    # run, Algorithm 1's globals first:
    #   shared[name]      theta^p ("perception") and each theta_i^d (by task), one flat vector each (whose views
    #                     are the network's parameters)
    #   counters, lock    T and each T_i, changed under the lock
    #   thresholds        Threshold_i by task
    #   optimizers[name]  SharedRMSProp of each network, with its shared g
    #   schedules[name]   anneal's (initial, start, end) for eta^p ("perception") and each eta_i^d
    #   local[slot]       a copy theta': net, flat[name] (views of net), params[task] (what gradients are taken of)
    #   config            its reward_scale[task] is read
    # then the machinery's: slots (RolloutSlots), stop (an Event), finite_gradient(thread, task, norm) and
    # log_episode(task, thread, reward, length, measures). game: reset() -> first frame; step(a) -> (r,
    # terminal, next frame or None); measures().
    frames = np.zeros((T_MAX + 1, FRAME_STACK, HEIGHT, WIDTH), dtype=np.uint8)  # s_t_start .. s_t
    actions = np.zeros(T_MAX, dtype=np.int64)
    rewards = np.zeros(T_MAX, dtype=np.float32)
    scale = run.config["reward_scale"][task]                 # deviation: c, cn and s x0.01, Battle x1
    frames[0], state = game.reset(), zero_state()            # a new episode's stack repeats its first frame
    episode_reward, episode_length = 0.0, 0
    while run.counters[task] <= run.thresholds[task] and not run.stop.is_set():   # while T_i <= Threshold_i
        # Deviation: at most cores + 2 threads run a rollout at once (Part II, RolloutSlots), so fewer updates
        # land between a thread's sync and its own; theta' is one copy per slot, which serves as one per thread,
        # since a rollout syncs it at its start and uses it only until its update.
        with run.slots as slot:
            local = run.local[slot]                                   # thread-specific theta^p', theta_i^d'
            local.flat["perception"].copy_(run.shared["perception"])  # synchronise theta^p' = theta^p
            local.flat[task].copy_(run.shared[task])                  # and theta_i^d' = theta_i^d
            start_state, done, n = state, False, 0                    # t_start = t, s_t is frames[0]; n = t - t_start
            with torch.no_grad():                                     # acting needs no gradients
                # Erratum: the paper's inner "while terminal s_t or t - t_start == t_max" is read as "until".
                while not done and n < T_MAX and not run.stop.is_set():
                    # Perform a_t according to pi(a_t | s_t; theta^p', theta_i^d')
                    actions[n], state = local.net.act(torch.from_numpy(frames[n:n + 1]), state, task, generator)
                    reward, done, frame = game.step(actions[n])       # r_t and s_t+1
                    rewards[n] = reward * scale
                    episode_reward += reward
                    n += 1                                            # t <- t + 1
                    if not done:
                        frames[n, :-1], frames[n, -1] = frames[n - 1, 1:], frame
            if n == 0:                                                # stopped before the first step
                break
            with run.lock:
                # Erratum: the paper's "T <- T" is T <- T + 1; both are advanced by n once a rollout (the same sum).
                run.counters["T"] += n
                run.counters[task] += n                               # T_i <- T_i + 1 for each step
                T, T_i = run.counters["T"], run.counters[task]
            episode_length += n
            # The rollout again with gradients: the CNN on all frames at once, the LSTM from the state saved at
            # t_start; the same theta' throughout, so the same gradient as keeping the acting graph. A
            # non-terminal s_t rides along for R.
            n_frames = n if done else n + 1
            logits, values, _ = local.net(torch.from_numpy(frames[:n_frames]), start_state, task)
            # R = 0 for terminal s_t, else V(s_t); an episode ended by its time limit is terminal, as the paper's
            # tasks have it (4.1: each episode ends after so many ticks).
            R = 0.0 if done else values[n].item()
            returns = torch.from_numpy(n_step_returns(rewards[:n], R))   # for i in t-1 .. t_start: R <- r_i + gamma R
            loss = a3c_loss(logits[:n], values[:n], torch.from_numpy(actions[:n]), returns)
            # Accumulate d theta^p and d theta_i^d over the rollout, from zero (Algorithm 1's "reset gradients"):
            # Algorithm 1 names eq. (3) only; the value's eq. (4) is accumulated too (A3C's critic). One vector,
            # perception first, then the head.
            d_theta = torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, local.params[task])])
            norm = float(d_theta.norm())
            if run.finite_gradient(thread_id, task, norm):            # a non-finite one is never applied
                if norm > GRAD_CLIP:                                  # deviation: the clip (Settings)
                    d_theta.mul_(GRAD_CLIP / norm)
                d_perception, d_head = d_theta.split([local.flat["perception"].numel(), local.flat[task].numel()])
                eta_p = anneal(T, *run.schedules["perception"])       # eta^p annealed with T
                eta_i = anneal(T_i, *run.schedules[task])             # eta_i^d annealed with T_i
                run.optimizers["perception"].step(d_perception, eta_p)   # asynchronous update of theta^p
                run.optimizers[task].step(d_head, eta_i)                 # and of theta_i^d
        if done:
            run.log_episode(task, thread_id, episode_reward, episode_length, game.measures())
            frames[0], state = game.reset(), zero_state()
            episode_reward, episode_length = 0.0, 0
        else:
            frames[0] = frames[n]


# ===========================================================================
# Part II: the machinery that runs Part I for real
# ===========================================================================
# None of this is in the paper. Each piece says why it is needed to run Algorithm 1 for hours on any
# machine: real games, 16 threads on few cores, engines that may die, Ctrl-C, resume, evaluation and figures.
import argparse
import collections
import contextlib
import csv
import ctypes
import fcntl
import functools
import gzip
import hashlib
import importlib
import io
import json
import re
import resource
import select
import signal
import sys
import tempfile
import threading
import time
import types
import warnings
from typing import Tuple

import vizdoom

HERE = os.path.dirname(os.path.abspath(__file__))
SCENARIOS = os.path.join(HERE, "scenarios")
MEDKIT_BONUS = 100             # c and cn: raw reward per medkit picked (x0.01 = +1; DoomTask.step)
STATUS_SECONDS, CHECKPOINT_SECONDS = 10, 300   # how often the status line is printed, and the checkpoint written
ETA_WINDOW = 60                # seconds of recent speed behind the status line's time left
REWARD_WINDOW = 20             # episodes in the status line's mean reward
MAX_GAME_STARTS = 5            # failed or stalled starts in a row of a thread before the run gives up
STALL_SECONDS = 30             # an engine call unanswered this long: its engine is gone (watch_engines)
STOP_STALL_SECONDS = 5         # the same while the run stops, every other thread leaving at its next step
JOIN_TICKS = 80                # run_workers' ticks (20 s) for the threads to leave once the run stops; then left
TICK_SECONDS = 0.25            # run_workers' loop: the watchdog, the status line and the checkpoint timer
MAX_BAD_UPDATES = 20           # non-finite gradients in a row before the run stops
SAME_SIGNAL_SECONDS = 0.5      # a stop signal this soon after the first repeats it; later ones quit at once
MALLOC_ARENAS = 2              # glibc malloc arenas for all threads (run_workers)
CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
ROLLOUT_SLOTS_OVER_CORES = 2   # rollouts run at once: cores + 2 (see RolloutSlots and results/throughput.md)
RECORD_MAX_STEPS = 600         # --record keeps at most this many agent steps (69 s of play; Battle: 3 MB)
RECORD_CAPTION = 24            # pixel rows below the screen for the two caption lines
RECORD_QUALITY = 70            # WebP quality: 4 to 5 kB a Battle frame; lower settings save little
PLOT_SMOOTH, PLOT_POINTS = 20, 200   # episodes in the plots' moving average; T_i at which a curve's seeds are averaged
ENGINE_FOLDER = "_vizdoom"     # ViZDoom's engine keeps its files in this folder of the working folder
CHECKPOINT_FILE, CONFIG_FILE, EPISODES_FILE, LOCK_FILE = "checkpoint.pt", "config.json", "episodes.csv", "trainer.lock"
ENGINE_MARK = "MSC_A3C_TRAINER"  # environment variable naming an engine's trainer (start_engine_cleaner)
ENGINE_EPISODES = 10_000       # episodes an engine plays before a new one takes its place (DoomTask.reset)
ENGINE_MB = 50                 # --threads' memory budget an engine (resident: 17 MB new, about 20-66 playing)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
CSV_FIELDS = ["wall_time", "task", "thread", "T", "T_i", "reward", "length", "health", "kills", "items", "medkits"]

ENGINE_ERRORS = (vizdoom.ViZDoomUnexpectedExitException, vizdoom.ViZDoomErrorException,   # a dying engine's: restart
                 vizdoom.ViZDoomIsNotRunningException, vizdoom.MessageQueueException, vizdoom.SharedMemoryException)


class Exit(Exception):
    """Exit(message, status), caught once in main: 2 bad input, 3 a busy run folder, 1 a failure, 128 + n signal n."""


def fail(message, status=2):
    """Bad input: an Exit of one line, raised before any work starts."""
    raise Exit(f"error: {message}", status)


def compiled(fn):
    """fn as TorchScript (run in C++ without Python's GIL), or fn itself where this torch cannot compile it."""
    try:
        with warnings.catch_warnings(action="ignore"):       # TorchScript is deprecated in torch 2.x
            return torch.jit.script(fn)
    except Exception:                                         # noqa: BLE001 - any failure: the eager twin
        return fn


# --- Tasks and games -------------------------------------------------------
# A task is a ViZDoom config: its map (doom_scenario_path), buttons (the head's actions), timeout and rewards. TASKS
# adds a title, random starts' maps, the reward scale, the measures logged and drawn (curve: c and cn by survival, the
# medkit bonus in their reward) and pickups, a step's rise of a game variable (c, cn: health); define_task adds more.
BUILT_IN = {"battle": dict(title="Battle", cfg="battle.cfg", maps=tuple(f"MAP{i:02d}" for i in range(1, 9)),
                           reward_scale=1.0, measures=("health", "kills", "items"), curve="reward"),
            "c": dict(title="Collect Medkits", cfg="c.cfg", reward_scale=0.01, medkit_bonus=MEDKIT_BONUS,
                      measures=("health", "medkits"), pickups="medkits", pickup_variables=("HEALTH",), curve="length"),
            "cn": dict(title="Collect Medkits and Navigate", cfg="cn.cfg", reward_scale=0.01, medkit_bonus=MEDKIT_BONUS,
                       measures=("health", "medkits"), pickups="medkits", pickup_variables=("HEALTH",), curve="length"),
            "s": dict(title="Shoot", cfg="s.cfg", reward_scale=0.01, measures=("kills",), curve="reward")}
MEASURE_VARIABLES = {"health": "HEALTH", "kills": "KILLCOUNT", "items": "ITEMCOUNT"}   # pickups: DoomTask counts
PICKUP_VARIABLES = ("HEALTH", "AMMO2")   # --task ...:pickups=R: a medkit raises health, a clip the bullets


def read_cfg(path):
    """A ViZDoom config's path, map file (or None), map name and button count, read without a game; else ValueError."""
    game = vizdoom.DoomGame()
    with tempfile.TemporaryFile() as said:      # ViZDoom warns on its own stderr: caught for our one line
        sys.stderr.flush()
        stderr = os.dup(2)
        os.dup2(said.fileno(), 2)
        try:
            loaded = game.load_config(path)
        except vizdoom.FileDoesNotExistException:
            loaded = None
        finally:
            os.dup2(stderr, 2)
            os.close(stderr)
        said.seek(0)
        warning = " ".join(said.read().decode(errors="replace").split())
    if loaded is None:
        raise ValueError(f"{path} not found")
    if not loaded:
        raise ValueError(f"ViZDoom cannot load {path}: " + warning.split('". ', 1)[-1])   # after '...from: "PATH".'
    wad = game.get_doom_scenario_path()  # ViZDoom resolves it from the cfg's folder; a bare name may be a stock map
    if wad and not os.path.isfile(wad):
        stock = os.path.join(vizdoom.scenarios_path, os.path.basename(wad))
        wad = stock if os.path.isfile(stock) else wad
    return dict(cfg=os.path.abspath(path), wad=wad or None, doom_map=game.get_doom_map(),
                n_actions=game.get_available_buttons_size())


def file_digest(path):
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def task_from_cfg(spec, path):
    """A built-in task's spec with what its cfg says; a cfg that cannot be read leaves `broken` (parse_tasks)."""
    try:
        info = read_cfg(path)
    except ValueError as error:
        return {**spec, "cfg": path, "wad": None, "n_actions": 0, "maps": (), "broken": str(error)}
    return {"maps": (info["doom_map"],), **spec, **info}


TASKS = {name: task_from_cfg(spec, os.path.join(SCENARIOS, spec["cfg"])) for name, spec in BUILT_IN.items()}


def define_task(name, cfg, scale=1.0, digests=None, pickups=None):
    """--task NAME=PATH.cfg[:SCALE][:pickups=REWARD]: add the cfg's task to TASKS, measured by health, kills and
    items; digests: the sha256 of cfg and map that a run recorded, which they must still have -> its task_defs."""
    # Items: ViZDoom's counter (0 on a map without any), or with pickups the rises of health or bullets, REWARD each.
    info = read_cfg(cfg)
    if info["wad"] is None or not os.path.isfile(info["wad"]):
        raise ValueError(f"{cfg} names no map that exists (doom_scenario_path: {info['wad']})")
    if info["n_actions"] == 0:
        raise ValueError(f"{cfg} gives no available_buttons")
    definition = dict(cfg=info["cfg"], scale=scale, cfg_sha256=file_digest(info["cfg"]),
                      wad_sha256=file_digest(info["wad"]), **({} if pickups is None else {"pickups": pickups}))
    if digests is not None and (digests["cfg_sha256"], digests["wad_sha256"]) != (
            definition["cfg_sha256"], definition["wad_sha256"]):
        raise ValueError(f"{cfg} or its map {info['wad']} changed since the run defined task {name!r}")
    counting = {} if pickups is None else dict(pickups="items", pickup_variables=PICKUP_VARIABLES, pickup_reward=pickups)
    TASKS[name] = dict(title=name, maps=(info["doom_map"],), reward_scale=scale, measures=tuple(MEASURE_VARIABLES),
                       curve="reward", definition=definition, **counting, **info)
    return definition


def restore_tasks(config):
    """Define again the tasks a run defined (its config's task_defs), checking their files; exit 2 if not."""
    def same(a, b):
        return {k: v for k, v in a.items() if k != "cfg"} == {k: v for k, v in b.items() if k != "cfg"}
    for name, definition in config.get("task_defs", {}).items():
        if same(TASKS.get(name, {}).get("definition", {}), definition):
            continue                                   # an earlier checkpoint of the same --eval defined it
        if name in TASKS:
            fail(f"task {name!r} is defined twice, differently, by the checkpoints given")
        cfg, shipped = definition["cfg"], os.path.join(SCENARIOS, os.path.basename(definition["cfg"]))
        if not os.path.isfile(cfg) and os.path.isfile(shipped):   # a run made in another clone of this project
            cfg = shipped                              # scenarios/'s; its digest still has to match (define_task)
        try:
            define_task(name, cfg, definition["scale"], definition, definition.get("pickups"))
        except ValueError as error:
            fail(f"the run's task {name!r} cannot be played again: {error}")


def pool_screen(screen: torch.Tensor) -> torch.Tensor:
    """A 120x160 grey screen to the network's 40x40 input (a deviation: the paper gives no size): the mean of
    each 3x4 block, floored. In torch, not numpy: numpy holds Python's GIL through these small sums, torch not."""
    return F.avg_pool2d(screen.unsqueeze(0).float(), (3, 4)).to(torch.uint8)[0]


POOL_SCREEN = compiled(pool_screen)


def preprocess(screen):
    """pool_screen of a numpy screen, as a numpy frame."""
    return POOL_SCREEN(torch.from_numpy(screen)).numpy()


class DoomTask:
    """One ViZDoom game of one task; a step repeats its action m tics. medkit_bonus: raw reward per rise of health."""
    asked, answered, left = 0, 0, False   # asked > answered: a call waits on the engine; left: by watch_engines

    def __init__(self, task, seed, medkit_bonus=0):
        self.spec = TASKS[task]
        self.pickup_reward = medkit_bonus + self.spec.get("pickup_reward", 0)   # raw reward of each pickup
        self.rng, self.seed, self.episodes = np.random.default_rng(seed), int(seed), 0
        self.buttons = np.eye(self.spec["n_actions"], dtype=np.uint8).tolist()
        self.counted = self.spec.get("pickups")             # the measure that counts pickups, if any
        self.variables = {m: getattr(vizdoom.GameVariable, MEASURE_VARIABLES[m])
                          for m in self.spec["measures"] if m in MEASURE_VARIABLES and m != self.counted}
        self.rising = [getattr(vizdoom.GameVariable, v) for v in self.spec.get("pickup_variables", ())]
        self.start(self.seed)

    def start(self, seed):
        """A new engine for the game: at first, and every ENGINE_EPISODES episodes (reset)."""
        game = self.game = vizdoom.DoomGame()
        game.load_config(self.spec["cfg"])
        game.set_doom_scenario_path(self.spec["wad"])
        game.set_screen_resolution(vizdoom.ScreenResolution.RES_160X120)
        game.set_screen_format(vizdoom.ScreenFormat.GRAY8)
        game.set_window_visible(False)
        game.set_sound_enabled(False)
        game.set_seed(seed % (2 ** 31))
        os.makedirs(ENGINE_FOLDER, exist_ok=True)   # engines started at once race to make it, and a loser segfaults
        game.init()
        mine = engines_where(lambda _, instance: instance == game.get_instance_id())
        self.engine = next(((pid, started) for pid, (started, _) in mine.items()), (None, 0))   # to kill it, if need be

    def reset(self, seed=None):
        """Start an episode (on a random map, for random starts) -> its first frame; seed (--eval): decides it alone."""
        self.asked += 1
        self.episodes += 1
        if self.episodes % ENGINE_EPISODES == 0:   # an engine grows by 0.28 MB a thousand episodes, for good (measured)
            self.game.close()
            self.start(self.seed + 7919 * (self.episodes // ENGINE_EPISODES))   # the restarts' seed rule (worker)
            if self.left:                          # replaced while it started: its thread leaves (worker)
                raise vizdoom.ViZDoomIsNotRunningException("left while its new engine started")
        if seed is not None:
            self.game.set_seed(seed)
            self.rng = np.random.default_rng(seed)
        maps = self.spec["maps"]
        if len(maps) > 1:
            self.game.set_doom_map(maps[self.rng.integers(len(maps))])
        self.game.new_episode()
        self.answered = self.asked
        self.screen = self.game.get_state().screen_buffer
        if self.rising:
            self.pickups, self.levels = 0, [self.game.get_game_variable(v) for v in self.rising]
        return preprocess(self.screen)

    def step(self, action):
        """Play one agent step: (reward, done, next frame or None when done)."""
        self.asked += 1
        reward = self.game.make_action(self.buttons[action], FRAME_SKIP)
        self.answered = self.asked
        if self.rising:
            levels = [self.game.get_game_variable(v) for v in self.rising]
            if any(now > before for now, before in zip(levels, self.levels)):   # only a pickup raises them
                self.pickups += 1
                reward += self.pickup_reward  # Deviation (measured): a medkit bonus, beside the map's reward for living
            self.levels = levels
        if self.game.is_episode_finished():
            return reward, True, None
        self.screen = self.game.get_state().screen_buffer   # the full screen, kept for --record
        return reward, False, preprocess(self.screen)

    def measures(self):
        """The task's measures at this moment (health, kills, items, medkits picked, where they apply)."""
        counted = {self.counted: self.pickups} if self.counted else {}
        return {m: self.game.get_game_variable(v) for m, v in self.variables.items()} | counted

    def close(self):
        """End the game; an engine already dead is no error."""
        with contextlib.suppress(*ENGINE_ERRORS):
            self.game.close()

    def kill(self):
        """SIGKILL the engine, if it still runs: watch_engines' remedy for one that stopped answering."""
        self.left = True
        kill_engine(*self.engine)


def training_games(config):
    """The run's games: DoomTask paying each task's medkit bonus of config (none for runs made before it)."""
    return lambda task, seed: DoomTask(task, seed, config.get("medkit_bonus", {}).get(task, 0))


# --- Engine processes: found, watched and never left behind ----------------
def engines_where(match):
    """The vizdoom engines (Linux) whose environment and +viz_instance_id pass match -> pid -> (start time, id)."""
    engines = {}
    for pid in filter(str.isdigit, os.listdir("/proc") if os.path.isdir("/proc") else ()):   # none: not Linux
        with contextlib.suppress(OSError, ValueError, IndexError), open(f"/proc/{pid}/cmdline", "rb") as cmdline:
            words = cmdline.read().split(b"\0")
            instance = words[words.index(b"+viz_instance_id") + 1].decode()   # ValueError: no engine's
            if os.path.basename(words[0]) == b"vizdoom":                       # only an engine's environment is read
                with open(f"/proc/{pid}/environ", "rb") as env:
                    if match(env.read().split(b"\0"), instance):
                        engines[int(pid)] = (start_time(pid), instance)
    return engines


def start_time(pid):
    """A process's start time in clock ticks since boot, telling it from a later one with its pid; 0 if gone."""
    with contextlib.suppress(OSError), open(f"/proc/{pid}/stat") as f:
        return f.read().rpartition(")")[2].split()[19]
    return 0


def kill_engine(pid, started):
    """SIGKILL the engine `pid` if that very process (its start time `started`) still runs."""
    with contextlib.suppress(OSError), open(f"/proc/{pid}/comm") as f:     # OSError: gone already
        if f.read().strip() == "vizdoom" and start_time(pid) == str(started):
            os.kill(int(pid), signal.SIGKILL)


def start_engine_cleaner():
    """Fork the engine cleaner (Linux), our end of its pipe open till this process ends, however it ends. Our engines
    inherit ENGINE_MARK in their environment; when the pipe closes, it SIGKILLs each and removes its shared memory."""
    read, held, trainer = *os.pipe(), os.getpid()   # held: our end, never closed
    os.environ[ENGINE_MARK] = f"{trainer}:{start_time(trainer)}"   # this process's own (not a parent's), before
    mark = f"{ENGINE_MARK}={os.environ[ENGINE_MARK]}".encode()      # any engine: each has it from its birth
    if os.fork() > 0:
        return os.close(read)
    try:                                   # the cleaner: plain Python only, no torch, no threads
        os.closerange(3, read)             # nothing but the pipe: not the run folder's lock, say
        os.closerange(read + 1, os.sysconf("SC_OPEN_MAX"))
        os.setsid()                        # a session of its own, deaf to Ctrl-C and SIGTERM: what stops the
        for s in STOP_SIGNALS:             # trainer's group leaves it to clean up
            signal.signal(s, signal.SIG_IGN)
        select.select([read], [], [])      # readable: closed, the trainer has gone (its engines live on, orphaned)
        for _ in range(3):                 # again: an engine caught in its exec has no command line yet
            for pid, (started, instance_id) in engines_where(lambda env, _: mark in env).items():
                kill_engine(pid, started)
                for kind in ("SM", "MQCtr", "MQDoom"):   # ViZDoom's shared memory and its two message queues
                    with contextlib.suppress(OSError):
                        os.unlink(f"/dev/shm/ViZDoom{kind}{instance_id}")
            time.sleep(TICK_SECONDS)
    finally:
        os._exit(0)


# --- Signals: one handler for the whole program ----------------------------
# A stop is state, not an exception thrown into running code (an `except` could eat it): the first signal, when it
# came, if the last checkpoint is written; stop_point reads it between phases, run_workers each tick, main at the end.
SIGNALS = types.SimpleNamespace(first=None, at=0.0, written=False)


def on_signal(signum, _frame):
    """A stop signal: the first is recorded for the phase running; a repeat, or one after the last checkpoint, exits."""
    now = time.time()
    if SIGNALS.written or SIGNALS.first is not None and now - SIGNALS.at >= SAME_SIGNAL_SECONDS:
        os._exit(128 + signum)
    if SIGNALS.first is None:                 # else a repeat within SAME_SIGNAL_SECONDS: timeout(1)'s echo
        SIGNALS.first, SIGNALS.at = signum, now   # said at once by a raw write: a print could land inside main's own
        os.write(2, f"\n{signal.Signals(signum).name}: stopping (again to quit at once)\n".encode())


def stop_point():
    """Between a command's phases: a signal since it began ends it here, with 128 + n."""
    if SIGNALS.first is not None:
        raise Exit(None, 128 + SIGNALS.first)


# --- The network compiled, flat shared weights, rollout slots ---------------
class OneTask(nn.Module):
    """MasterSlaveNet's forward and act for one task, typed for TorchScript over the same layers (tests: equal)."""

    def __init__(self, net, task):
        super().__init__()
        self.cnn, self.lstm, self.head = net.cnn, net.lstm, net.heads[task]

    def forward(self, frames: torch.Tensor, state: Tuple[torch.Tensor, torch.Tensor]):
        out, state = self.lstm(self.cnn(standardise(frames)), state)
        out = self.head(out)
        return out[:, :-1], out[:, -1], state

    @torch.jit.export
    def act(self, frames: torch.Tensor, state: Tuple[torch.Tensor, torch.Tensor],
            generator: torch.Generator) -> Tuple[int, Tuple[torch.Tensor, torch.Tensor]]:
        lstm = self.lstm
        h, c = torch.lstm_cell(self.cnn(standardise(frames)), [state[0], state[1]],
                               lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
        return int(torch.multinomial(F.softmax(self.head(h)[:, :-1], 1), 1, generator=generator).item()), (h, c)


class CompiledNet(MasterSlaveNet):
    """MasterSlaveNet with forward and act one TorchScript call each, without the GIL (1.2x, results/throughput.md)."""

    def forward(self, frames, state, task):
        return self.compiled[task](frames, state)

    def act(self, frames, state, task, generator):
        return self.compiled[task].act(frames, state, generator)


@functools.lru_cache(maxsize=None)
def torchscript_compiles():
    """Whether this torch compiles OneTask: where it cannot, rollout slots get the plain MasterSlaveNet."""
    return not isinstance(compiled(OneTask(MasterSlaveNet({"probe": 1}), "probe")), OneTask)


def compiled_path():
    """What the run prints: which path the network's passes take (the loss and RMSProp are plain torch)."""
    return "acting: TorchScript" if torchscript_compiles() else "acting: eager (this torch cannot compile it)"


def flatten_into(params):
    """Make `params` views of one new contiguous vector, so syncs and updates are single tensor ops."""
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    for p, piece in zip(params, flat.split([p.numel() for p in params])):
        p.data = piece.view_as(p)
    return flat


def parameter_groups(net):
    """The networks of section 3.4, each as one flat vector: 'perception' and one per task head."""
    return {"perception": flatten_into(net.perception()),
            **{task: flatten_into(list(head.parameters())) for task, head in net.heads.items()}}


def local_network(tasks):
    """A rollout slot's copy theta^p', theta_i^d', synced at each rollout's start: cores + 2 serve 16 threads."""
    sizes = {t: TASKS[t]["n_actions"] for t in tasks}
    net = CompiledNet(sizes) if torchscript_compiles() else MasterSlaveNet(sizes)
    flat = parameter_groups(net)
    if torchscript_compiles():                       # after flattening: the compiled modules hold the views
        net.compiled = {task: compiled(OneTask(net, task)) for task in tasks}
    return types.SimpleNamespace(net=net, flat=flat,
                                 params={t: net.perception() + list(net.heads[t].parameters()) for t in tasks})


class RolloutSlots:
    """At most n rollouts at once, the rest wait first come first served; `with slots as k`: k names its theta' copy."""

    def __init__(self, n):
        self.free, self.mutex, self.waiting = list(range(n)), threading.RLock(), collections.deque()
        self.held = {}                   # thread -> its slot

    def __enter__(self):
        with self.mutex:
            if self.free:
                slot = self.held[threading.get_ident()] = self.free.pop()
                return slot
            turn = [threading.Lock(), None]
            turn[0].acquire()
            self.waiting.append(turn)
        turn[0].acquire()                # released by the thread that hands its slot over, in turn[1]
        self.held[threading.get_ident()] = turn[1]
        return turn[1]

    def __exit__(self, *exc):
        with self.mutex:
            slot = self.held.pop(threading.get_ident(), None)
            if slot is not None:         # None: the slot was forfeited while its thread stalled (forfeit)
                self.add(slot)

    def forfeit(self, thread):
        """Take back the slot of `thread`, left behind by watch_engines, never to be handed over by it; whether held."""
        with self.mutex:
            return self.held.pop(thread, None) is not None

    def add(self, slot):
        """Give `slot` to the first thread waiting, or free it: a rollout's, or a new one in place of a forfeited."""
        with self.mutex:
            if self.waiting:
                turn = self.waiting.popleft()
                turn[1] = slot
                turn[0].release()
            else:
                self.free.append(slot)


def batch_scheduling():
    """Linux: mark this thread, and the engine it starts, as a batch job, preempted less on wake-ups."""
    with contextlib.suppress(AttributeError, OSError):   # not Linux, or a sandbox that refuses it: only slower
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))


# --- Threads: one runner for training, evaluation and the benchmark, which watches and restarts them ---
class Crew:
    """What the runner and threads share, filled whole by a command: body(crew, thread_id, task, game, generator)."""

    def __init__(self, name, threads, body, make_env, seed, tasks=(), n_slots=0, rng_states=None):
        self.name, self.threads, self.body, self.make_env, self.seed = name, threads, body, make_env, seed
        self.rng_states, self.games, self.generators = rng_states or {}, {}, {}   # resumed ones; by thread
        self.lock, self.stop, self.errors, self.ready = threading.Lock(), threading.Event(), [], 0
        self.restarts, self.replace = collections.Counter(), collections.deque()   # by task; threads to start
        self.failed_starts = collections.Counter()          # by thread: starts in a row that failed or stalled
        self.tasks, self.slots = tasks, RolloutSlots(n_slots)   # theta' copies of these tasks, one a slot
        self.local = [stop_point() or local_network(tasks) for _ in range(n_slots)]


class Starting:
    """A start as watch_engines sees it: one call unanswered till the game is made; its kill does nothing (worker)."""
    asked, answered, kill = 1, 0, staticmethod(lambda: None)


def worker(crew, thread_id, replaced=False):
    """Its game and RNG (new seeds if replacing), then the body; an engine error replaces it, others stop the run."""
    task = crew.threads[thread_id]
    # An engine that dies in its start-up crashes ViZDoom 1.3.2 (close() reads unmade state; test_msc.py): none is
    # killed then (Starting); signals go to the main thread, and the engines started here inherit this mask.
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    torch.set_num_threads(1)
    batch_scheduling()
    seed = crew.seed + thread_id + (7919 * crew.restarts[task] if replaced else 0)
    generator = torch.Generator().manual_seed(seed)
    if thread_id in crew.rng_states and not replaced:   # --resume: the action sampling goes on where it was
        generator.set_state(crew.rng_states[thread_id])
    crew.generators[thread_id] = generator
    starting = crew.games[thread_id] = Starting()
    game = None
    try:
        game = crew.make_env(task, seed)
        with crew.lock:
            if crew.games.get(thread_id) is not starting:   # left by watch_engines as stalled, and replaced
                return
            crew.games[thread_id] = game
            crew.ready += 1
        crew.body(crew, thread_id, task, game, generator)
    except ENGINE_ERRORS as error:                    # the rollout or episode in progress is dropped
        if replace(crew, thread_id, game or starting, f"{type(error).__name__}: {error}"):
            print(f"thread {thread_id} ({task}): game failed ({type(error).__name__}); restarting it",
                  file=sys.stderr, flush=True)
    except BaseException as error:                                    # noqa: BLE001 - reported by main
        crew.errors.append(f"thread {thread_id} ({task}): {type(error).__name__}: {error}")
        crew.stop.set()
    finally:
        if game is not None:
            game.close()


def replace(crew, thread_id, game, why):
    """The one restart path: take `game` from its thread once (worker and watchdog may both see it dead); unless the run
    stops, queue a new worker -> None if taken, else whether queued. MAX_GAME_STARTS failed starts in a row stop it."""
    with crew.lock:
        if crew.games.get(thread_id) is not game:
            return None
        crew.games[thread_id] = None                  # so the old thread leaves if it ever wakes
        if crew.stop.is_set():                        # stopping: nothing is counted or started
            return False
        crew.failed_starts[thread_id] = crew.failed_starts[thread_id] + 1 if isinstance(game, Starting) else 0
        if crew.failed_starts[thread_id] >= MAX_GAME_STARTS:
            crew.errors.append(f"thread {thread_id} ({crew.threads[thread_id]}): {MAX_GAME_STARTS} starts failed: "
                               f"{why}")
            crew.stop.set()
            return False
        crew.restarts[crew.threads[thread_id]] += 1
        crew.replace.append(thread_id)
        return True


def watch_engines(crew, workers, seen):
    """Replace the workers whose engine has left a call unanswered STALL_SECONDS; seen: thread -> (call, ticks)."""
    # An engine killed holding its message queue's lock leaves its game waiting for good (ViZDoom 1.3.2 raises nothing;
    # results/robustness.md), as does a start never answered (no deadline there): the thread left, its engine killed
    # (not a start's: Starting), a new rollout slot in place of any it held.
    limit = STOP_STALL_SECONDS if crew.stop.is_set() else STALL_SECONDS
    for thread_id, game in list(crew.games.items()):
        waiting = game is not None and game.asked > game.answered and thread_id in workers
        call = (game, game.asked) if waiting and workers[thread_id].is_alive() else None
        last, ticks = seen.get(thread_id, (None, 0))
        ticks = ticks + 1 if call is not None and call == last else 0
        seen[thread_id] = (call, ticks)
        if ticks * TICK_SECONDS < limit:              # ticks, not the clock: a Ctrl-Z pause is no stall
            continue
        start = isinstance(game, Starting)
        restarted = replace(crew, thread_id, game, f"its engine did not answer in {limit} s")
        if restarted is None:                         # its worker took it first, after an engine error
            continue
        print(f"thread {thread_id} ({crew.threads[thread_id]}): its engine has not answered "
              + ("its start for " if start else "for ") + f"{limit} s; " + ("leaving it" if start else "killing it")
              + (" and starting the thread again" if restarted else ""), file=sys.stderr, flush=True)
        if crew.slots.forfeit(workers.pop(thread_id).ident):
            crew.local.append(local_network(crew.tasks))
            crew.slots.add(len(crew.local) - 1)
        game.kill()


def run_workers(crew, on_tick=None, on_end=None):
    """A worker per thread; until all leave or the run stops: watch engines, start replacements, on_tick every
    TICK_SECONDS; then a join with a deadline, and on_end. The ending is raised here once (an error, or a signal)."""
    def start_worker(thread_id, replaced=False):
        thread = threading.Thread(target=worker, args=(crew, thread_id, replaced), daemon=True,
                                  name=f"worker-{thread_id}-{crew.threads[thread_id]}")
        thread.start()
        return thread

    with contextlib.suppress(OSError, AttributeError):   # not glibc (macOS, musl): nothing to do
        ctypes.CDLL(None).mallopt(-8, MALLOC_ARENAS)     # M_ARENA_MAX: 16 threads' arenas fragment, memory creeps
    SIGNALS.written = False                           # this run's last checkpoint is not
    workers, seen = {} if SIGNALS.first else {i: start_worker(i) for i in range(len(crew.threads))}, {}   # stopped?
    try:  # until every worker has left (a worker queues its replacement first) or the run stops
        while (any(w.is_alive() for w in workers.values()) or crew.replace) and not crew.stop.is_set():
            while crew.replace:
                thread_id = crew.replace.popleft()
                workers[thread_id] = start_worker(thread_id, replaced=True)
            time.sleep(TICK_SECONDS)
            if SIGNALS.first:                         # the stop, heard within a tick
                crew.stop.set()
            watch_engines(crew, workers, seen)
            if on_tick:
                on_tick()
    finally:
        crew.stop.set()
        for _ in range(JOIN_TICKS):                   # a join that still watches the engines, and has a deadline
            if not any(w.is_alive() for w in workers.values()):
                break
            time.sleep(TICK_SECONDS)
            watch_engines(crew, workers, seen)
        if left := [w.name for w in workers.values() if w.is_alive()]:
            crew.errors.append(f"{', '.join(left)} did not stop {JOIN_TICKS * TICK_SECONDS:.0f} s after the run")
        if on_end:                                    # training's last checkpoint: a signal then changes nothing
            on_end()
    if crew.errors:
        raise Exit(f"error: the {crew.name} stopped: {'; '.join(crew.errors)}", 1)
    stop_point()


def duration(seconds):
    """Seconds as 1h02m, 3m05s or 42s."""
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


# --- One training: its folder, Algorithm 1's globals and threads, status line, checkpoints and files ---------
class Training:
    """One training, start to end: actor_learner's `run` (Algorithm 1's globals), its crew, status line and files."""

    def __init__(self, config, make_env=None, state=None, threads=None, body=actor_learner, lock_file=None,
                 name="run"):
        state, tasks, threads = state or {}, config["tasks"], config["thread_tasks"] if threads is None else threads
        self.config = config                                 # as config.json has it; the checkpoint keeps it too
        torch.manual_seed(config["seed"])                    # the global shared theta^p, theta_1^d .. theta_k^d
        self.shared = parameter_groups(MasterSlaveNet({t: TASKS[t]["n_actions"] for t in tasks}))
        self.optimizers = {network: SharedRMSProp(flat) for network, flat in self.shared.items()}
        for network, flat in self.shared.items() if state else ():
            flat.copy_(state["params"][network])
            self.optimizers[network].g.copy_(state["rmsprop_g"][network])
        self.counters = {"T": 0, **{t: 0 for t in tasks}, **state.get("counters", {})}
        self.thresholds = config["thresholds"]
        self.schedules = config.get("schedules") or schedules(config)   # kept by a resume's --steps
        self.crew = Crew(name, threads, lambda crew, *args: body(self, *args), make_env or training_games(config),
                         config["seed"] * 1000 + 1000003 * config["resumes"], tasks,   # new seeds at each resume
                         min(CORES + ROLLOUT_SLOTS_OVER_CORES, len(threads)), state.get("rng_states"))
        self.lock, self.stop, self.slots, self.local = self.crew.lock, self.crew.stop, self.crew.slots, self.crew.local
        self.recent = {t: collections.deque(maxlen=REWARD_WINDOW) for t in tasks}   # the status line's rewards
        self.bad_updates, self.bad_in_a_row = collections.Counter(), collections.Counter()
        self.started, self.log, self.lock_file = time.time() - state.get("elapsed", 0.0), None, lock_file   # resumed

    @classmethod
    def new(cls, args):
        """A new run: its folder made (or a stopped start's, holding only its lock, taken over), locked, config.json."""
        config = make_config(args)
        stop_point()
        folder = config["run_dir"]
        if not (os.path.isdir(folder) and set(os.listdir(folder)) <= {LOCK_FILE}):
            new_path(folder, "--run-dir, or --resume it", "run folder ")
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as error:
            fail(f"run folder {folder} cannot be made ({error.strerror}); choose another --run-dir")
        lock = lock_run_folder(folder)
        engines_ready(args, undo=lambda: (os.remove(lock.name), os.rmdir(folder)))
        write_whole(os.path.join(folder, CONFIG_FILE), json.dumps(config, indent=2).encode())
        return cls.announced(config, None, lock)

    @classmethod
    def resume(cls, args):
        """--resume: the run from its checkpoint (or config.json: T = 0), its --steps extended -> None if finished."""
        folder = args.resume
        if args.task:                                        # refused before its lock file is touched
            fail("--task cannot be given with --resume; the run keeps its own task definitions")
        path, config_path = os.path.join(folder, CHECKPOINT_FILE), os.path.join(folder, CONFIG_FILE)
        lock = lock_run_folder(folder) if os.path.isfile(path) or os.path.isfile(config_path) else None   # first:
        state = cls.load(path) if os.path.isfile(path) or not os.path.isfile(config_path) else None   # a busy run
        config = dict(state["config"]) if state else run_config(folder)                  # is not read half-written
        restore_tasks(config)                                # (load's did it already: the same definitions)
        if args.target is not None and args.target != config["target"] or args.subtasks is not None and \
                parse_tasks(args.target or config["target"], args.subtasks, config["threads"]) != config["subtasks"]:
            fail(f"{folder} trains {'+'.join(config['tasks'])}; --resume continues it with the same tasks")
        for option in ("threads", "seed", "lr_perception", "lr_heads", "lr_sample", "map_rewards", "run_dir"):
            if getattr(args, option) not in (None, False):
                fail(f"--{option.replace('_', '-')} cannot change on --resume; the run keeps its own")
        counters = state["counters"] if state else dict.fromkeys(["T", *config["tasks"]], 0)
        if args.steps is not None:                           # --steps may extend a finished run
            reached = config.get("schedules") or schedules(config)
            config.update(steps=args.steps, thresholds=thresholds(config["target"], config["thread_tasks"], args.steps))
            config["schedules"] = cls.continued(reached, counters, schedules(config))
        if all(counters[t] >= n for t, n in config["thresholds"].items()):
            print(f"{folder} has finished at T={counters['T']}; a larger --steps trains it on")
            return None
        config["tensorboard"] = config.get("tensorboard", False) or args.tensorboard   # on, once asked for
        config["resumes"] = config.get("resumes", 0) + (state is not None)            # from T = 0: the same seeds
        config["run_dir"] = folder
        stop_point()
        engines_ready(args)
        write_whole(config_path, json.dumps(config, indent=2).encode())   # its resumes counted, its --steps
        return cls.announced(config, state, lock)

    @classmethod
    def announced(cls, config, state, lock):
        """The run's first line, said before its networks compile (a stop then leaves its folder named), -> it."""
        rates = " ".join(f"eta_{t}={lr:.2e}" for t, lr in config["lr_heads"].items())
        print(f"run folder: {config['run_dir']}  threads: {dict(collections.Counter(config['thread_tasks']))}  eta^p="
              f"{config['lr_perception']:.2e}  {rates}" + (f"  resumed at T={state['counters']['T']}" if state
                                                           else "") + f"  {compiled_path()}", flush=True)
        return cls(config, state=state, lock_file=lock)

    @staticmethod
    def continued(reached, counters, ends):
        """A resume's new --steps: each rate anneals on from the value it has reached to the final rate at its end."""
        return {name: (anneal(counters["T" if name == "perception" else name], *reached[name]),
                       counters["T" if name == "perception" else name], end) for name, (_, _, end) in ends.items()}

    def learn(self):
        """Algorithm 1 on the crew's threads; the status line, timed checkpoints, episodes.csv -> the counters."""
        try:
            start, kept = dict(self.counters), self.cut_episodes()
            csv_file = open(os.path.join(self.config["run_dir"], EPISODES_FILE), "a", newline="")
            writer = csv.DictWriter(csv_file, CSV_FIELDS)
            if csv_file.tell() == 0:                      # a new file (a resumed run appends to its own)
                writer.writeheader()
            board = live_curves(self, start, kept) if self.config.get("tensorboard") else None
            self.log, now = (csv_file, writer, board), time.time()
            self.begun, self.checkpointed = (now, start["T"]), now
            self.history = collections.deque([self.begun], maxlen=int(ETA_WINDOW / STATUS_SECONDS) + 1)
            run_workers(self.crew, self.tick, self.end)
        finally:                             # the folder free again: a caller's resume in this process may lock it
            self.lock_file and self.lock_file.close()
        return dict(self.counters)

    def tick(self):
        """run_workers' tick: the status line (and curves) when due, the timed checkpoint when due."""
        now = time.time()
        if now - self.history[-1][0] >= STATUS_SECONDS:
            line, point, curves = self.status(self.begun[0], self.history)
            for tag, value in (curves.items() if self.log[2] else ()):
                self.log[2]["run"].add_scalar(tag, value, point[1])
            self.history.append(point)
            print(line, flush=True)
        if now - self.checkpointed >= CHECKPOINT_SECONDS:
            self.checkpointed = now
            try:
                self.save()
            except Exit as error:                     # the run goes on; the next timer tries again
                print(f"msc_a3c.py: {error.args[0]}", file=sys.stderr, flush=True)

    def end(self):
        """The last checkpoint, and the closing lines; a signal while it is written comes after the run's end."""
        heard, (csv_file, _, board) = SIGNALS.first, self.log
        with self.lock:
            self.log = None
        for file in [csv_file, *(board or {}).values()]:
            file.close()
        self.save()
        SIGNALS.first, SIGNALS.written = heard, True
        if not self.crew.errors:
            print(self.status(self.begun[0], [self.begun])[0].replace(" steps/s", " steps/s (mean)", 1), flush=True)
            print(f"checkpoint: {os.path.join(self.config['run_dir'], CHECKPOINT_FILE)}", flush=True)

    def status(self, started, history):
        """The line and curves; history: (time, T) of past lines: speed since the last, time left from the oldest."""
        now = time.time()
        with self.lock:
            counters = dict(self.counters)
        T, total = counters["T"], sum(self.thresholds.values())
        rate = (T - history[-1][1]) / max(now - history[-1][0], 1e-9)
        window_rate = (T - history[0][1]) / max(now - history[0][0], 1e-9)
        eta = duration(max(total - T, 0) / window_rate) if window_rate > 0 else "?"
        rss = "?"
        with contextlib.suppress(OSError), open("/proc/self/statm") as f:    # resident memory now (Linux only)
            rss = f"{int(f.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2 ** 20:.0f}"
        parts = [f"[{now - started:7.0f}s] T={T} {100 * min(T / total, 1):.1f}% {eta} left "
                 f"{rate:.0f} steps/s {rate * FRAME_SKIP:.0f} frames/s rss={rss}MB"]
        curves = {"agent steps per s": rate}
        for name, schedule in self.schedules.items():          # eta^p with T, each eta_i^d with its T_i
            curves[f"learning rate/{name}"] = anneal(counters["T" if name == "perception" else name], *schedule)
        for task in self.config["tasks"]:
            mean = f"{np.mean(self.recent[task]):.2f}" if self.recent[task] else "-"
            faults = "".join(f" {name}={counts[task]}" for name, counts in
                             (("restarts", self.crew.restarts), ("nonfinite", self.bad_updates)) if counts[task])
            parts.append(f"{task}: T_i={counters[task]} lr={curves[f'learning rate/{task}']:.2e} R={mean}{faults}")
        return " | ".join(parts), (now, T), curves

    def finite_gradient(self, thread_id, task, norm):
        """Whether a gradient may be applied: non-finite ones are counted, and MAX_BAD_UPDATES in a row stop the run."""
        if math.isfinite(norm):
            self.bad_in_a_row[thread_id] = 0
            return True
        self.bad_in_a_row[thread_id] += 1
        with self.lock:
            self.bad_updates[task] += 1
        if self.bad_in_a_row[thread_id] >= MAX_BAD_UPDATES:
            raise FloatingPointError(f"{self.bad_in_a_row[thread_id]} non-finite gradients in a row")
        return False

    def log_episode(self, task, thread_id, reward, length, measures):
        """An episode's row and curves while learn holds the log open (never after), its reward in the status line."""
        with self.lock:
            self.recent[task].append(reward)
            if self.log is not None:
                csv_file, writer, board = self.log
                writer.writerow(dict(wall_time=f"{time.time() - self.started:.1f}", task=task, thread=thread_id,
                                     T=self.counters["T"], T_i=self.counters[task], reward=f"{reward:.4g}",
                                     length=length, **measures))
                csv_file.flush()
                board_episode(board, task, self.counters[task], dict(reward=reward, length=length, **measures))

    def save(self):
        """The checkpoint (its layout: here and in load) written whole, TensorBoard flushed; else an Exit."""
        with self.lock:
            counters = dict(self.counters)
        state = {"config": self.config, "counters": counters, "elapsed": time.time() - self.started,
                 "params": {k: v.clone() for k, v in self.shared.items()},
                 "rmsprop_g": {k: o.g.clone() for k, o in self.optimizers.items()},
                 "rng_states": {i: g.get_state() for i, g in list(self.crew.generators.items())}}
        buffer = io.BytesIO()                 # serialised first: a full disk then fails a plain write, with errno
        torch.save(state, buffer)
        for curves in (self.log[2] or {}).values() if self.log else ():
            curves.flush()
        path = os.path.join(self.config["run_dir"], CHECKPOINT_FILE)
        try:
            write_whole(path, buffer.getbuffer())
        except OSError as error:
            raise Exit(f"error: checkpoint not written in {self.config['run_dir']}: {error.strerror}; the last good "
                       f"one is kept", 1) from None
        return path

    @staticmethod
    def load(path):
        """A checkpoint written by save -> its state, or a one-line error (exit 2) if it is not one."""
        if not os.path.isfile(path):
            fail(f"checkpoint not found: {path}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # noqa: BLE001 - any unreadable file is the same user error
            # weights_only's refusal runs to lines urging weights_only=False, unsafe for a file of unknown origin
            detail = ("torch cannot read it as tensors and plain data" if "Weights only load" in str(error)
                      else "torch cannot read it: " + (str(error).strip().splitlines() or [""])[0][:160])
            fail(f"not a readable msc_a3c checkpoint: {path} ({type(error).__name__}: {detail})")
        try:
            tasks = state["config"]["tasks"]
            if missing := {"perception", *tasks} - set(state["params"]):
                raise ValueError(f"it lacks {sorted(missing)}")
        except Exception as error:  # noqa: BLE001 - any other content is the same user error
            fail(f"not a readable msc_a3c checkpoint: {path} ({type(error).__name__}: {error})")
        restore_tasks(state["config"])
        if unknown := set(tasks) - set(TASKS):
            fail(f"not a readable msc_a3c checkpoint: {path} (tasks {sorted(unknown)} are neither built in nor "
                 f"defined)")
        return state

    def cut_episodes(self):
        """episodes.csv cut to the rows with T <= the checkpoint's (later ones the resume plays again) -> rows kept."""
        path, at_T = os.path.join(self.config["run_dir"], EPISODES_FILE), CSV_FIELDS.index("T")
        if not os.path.isfile(path):
            return []
        with open(path, newline="") as f:
            lines = f.readlines()
        keep = 1                                        # the header; a last line cut short by the kill is no row
        while keep < len(lines) and lines[keep].endswith("\n") and int(lines[keep].split(",")[at_T]) <= \
                self.counters["T"]:
            keep += 1
        if keep < len(lines):
            write_whole(path, "".join(lines[:keep]).encode())
        return list(csv.DictReader(lines[:keep]))


def live_curves(run, start, kept):
    """--tensorboard's writers (tasks by T_i, the run by T), purged from the checkpoint on, kept episodes rewritten."""
    from torch.utils.tensorboard import SummaryWriter     # optional: only --tensorboard needs it
    board = {name: SummaryWriter(os.path.join(run.config["run_dir"], "tensorboard", name), flush_secs=STATUS_SECONDS,
                                 purge_step=start[counter])
             for name, counter in [("run", "T")] + [(f"task-{t}", t) for t in run.config["tasks"]]}
    for row in kept:
        if int(row["T_i"]) == start[row["task"]]:
            values = {k: float(v) for k, v in row.items() if k not in CSV_FIELDS[:5] and v != ""}
            board_episode(board, row["task"], start[row["task"]], values)
    return board


def board_episode(board, task, T_i, values):
    """An episode's reward, length and measures on its task's TensorBoard curves at T_i (no board: nothing)."""
    for name, value in (values.items() if board else ()):
        board[f"task-{task}"].add_scalar(name, value, T_i)


def write_whole(path, data):
    """data to path.tmp, renamed to path: no reader sees half a file, and a failed write leaves no .tmp behind."""
    try:
        with open(path + ".tmp", "wb") as f:
            f.write(data)
        os.replace(path + ".tmp", path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            os.remove(path + ".tmp")
        if isinstance(error, OSError):                # said of the file meant, not of its .tmp
            raise OSError(error.errno, error.strerror, path) from None
        raise


def lock_run_folder(run_dir):
    """An exclusive lock on the run folder while its handle is open; a second trainer exits 3, before any game."""
    handle = open(os.path.join(run_dir, LOCK_FILE), "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        fail(f"run folder {run_dir} is being trained by process {handle.read().strip() or '?'}; "
             f"wait for it, or stop it first", status=3)
    handle.truncate(0)
    print(os.getpid(), file=handle, flush=True)
    return handle


def new_path(path, option, name=""):
    """A file or folder the command makes: refused (exit 2) if it exists, so that nothing a user made is overwritten."""
    if os.path.exists(path):
        fail(f"{name}{path} exists; choose another {option}")


def engines_ready(args, undo=lambda: None):
    """Before a command's first engine: the engines' folder made (else undo(), and one line), the cleaner started."""
    try:
        os.makedirs(ENGINE_FOLDER, exist_ok=True)
    except OSError as error:
        undo()                                    # what the command made just now: bad input leaves nothing
        fail(f"ViZDoom keeps its files in ./{ENGINE_FOLDER}/ of the working folder, and it cannot be made "
             f"there ({error.strerror}); run from a writable folder")
    if args.command_line and hasattr(os, "fork") and os.path.isdir("/proc"):
        start_engine_cleaner()                    # the command line: engines never outlive it


# --- 4.5 Evaluation: play a trained agent on its target task ---------------
def evaluate(state, episodes, seed, make_env=None, record=None, threads=1):
    """The checkpoint's target played `episodes` times, each from its own seed, on `threads` games -> the outcomes."""
    # record: a list receiving (screen, episode, step, reward so far, measures) of every screen seen (one game).
    task = state["config"]["target"]
    local = local_network([task])                     # compiled like a rollout slot's; only read, by every game
    for name, flat in local.flat.items():
        flat.copy_(state["params"][name])
    run = types.SimpleNamespace(net=local.net, queue=collections.deque(range(episodes)), claims={},
                                results=[None] * episodes, record=record)   # episodes to play, in play (by thread)
    run_workers(Crew("evaluation", [task] * threads, functools.partial(play_episodes, run), make_env or DoomTask, seed))
    return run.results


def play_episodes(run, crew, thread_id, task, game, generator):
    """--eval's loop: the next episode (or one a replaced thread left unfinished) from its own seed, to run.results."""
    torch.set_grad_enabled(False)                     # in this thread only: acting needs no gradients
    frames = np.empty((1, FRAME_STACK, HEIGHT, WIDTH), dtype=np.uint8)
    while not crew.stop.is_set():
        with crew.lock:
            if thread_id not in run.claims:
                if not run.queue:
                    return
                run.claims[thread_id] = run.queue.popleft()
            episode = run.claims[thread_id]
        own_seed = int(np.random.SeedSequence([crew.seed, episode]).generate_state(1)[0])  # game and sampling
        frames[0] = game.reset(own_seed)
        generator.manual_seed(own_seed)
        state, total, length, done = zero_state(), 0.0, 0, False
        if run.record is not None:                    # an episode played again is recorded once
            run.record[:] = [r for r in run.record if r[1] != episode + 1]
        while not done and not crew.stop.is_set():
            if run.record is not None and len(run.record) < RECORD_MAX_STEPS:
                run.record.append((game.screen, episode + 1, length, total, game.measures()))
            action, state = run.net.act(torch.from_numpy(frames), state, task, generator)
            reward, done, frame = game.step(action)
            total, length = total + reward, length + 1
            if not done:
                frames[0, :-1], frames[0, -1] = frames[0, 1:].copy(), frame
        if done:
            run.results[episode] = {"episode": episode + 1, "seed": own_seed, "reward": total, "length": length,
                                    **game.measures()}
            del run.claims[thread_id]


def episodes_path(out):
    """Where the evaluation's episodes go beside its table `out`: eval.csv -> eval.episodes.csv."""
    return (out[:-4] if out.endswith(".csv") else out) + ".episodes.csv"


def evaluation_table(args):
    """--eval, Table 1: a row per checkpoint (mean, std of reward, length, Frag, Items), one per episode beside."""
    out, paths, episodes, record = args.out or "evaluation.csv", args.eval, args.episodes, args.record
    states = [Training.load(path) for path in paths]
    if len(targets := {state["config"]["target"] for state in states}) > 1:
        fail(f"--eval checkpoints play different targets ({', '.join(sorted(targets))}); give one target's")
    for path in (out, episodes_path(out)):          # all checked before any game starts
        new_path(path, "--out for the evaluation table")
    stop_point()
    engines_ready(args)
    seed, task = 1 if args.seed is None else args.seed, states[0]["config"]["target"]
    measures = ["reward", "length", *sorted(TASKS[task]["measures"], key=("kills", "items", "medkits", "health").index)]
    rows, played, screens = [], [], None if record is None else []
    games = 1 if record is not None else min(args.threads or CORES, episodes)   # --record: one game, in order
    for path, state in zip(paths, states):
        results = evaluate(state, episodes, seed, record=screens, threads=games)
        row = {"checkpoint": path, "target": task, "subtasks": "+".join(state["config"]["subtasks"]) or "none",
               "steps": state["counters"]["T"], "episodes": episodes}
        played += [{"checkpoint": path, "episode": r["episode"], "seed": r["seed"], **{m: r[m] for m in measures}}
                   for r in results]
        for m in measures:
            values = np.array([r[m] for r in results], dtype=float)
            row[f"{m}_mean"], row[f"{m}_std"] = round(values.mean(), 3), round(values.std(), 3)
        rows.append(row)
    print(f"{TASKS[task]['title']}: {episodes} episodes per agent, seed {seed}, {games} games at once")
    print(f"{'agent, run folder, T':60s} " + " ".join(f"{m.title().replace('Kills', 'Frag'):>17s}" for m in measures))
    for row in rows:
        kind = task + ("+" + row["subtasks"] if row["subtasks"] != "none" else " (A3C)")
        name = f"{kind}, {os.path.basename(os.path.dirname(os.path.abspath(row['checkpoint'])))}, T={row['steps']}"
        print(f"{name:60s} " + " ".join(f"{row[m + '_mean']:8.2f} +- {row[m + '_std']:<4.2f}" for m in measures))
    stop_point()
    for path, table in ((episodes_path(out), played), (out, rows)):   # the table last: its file says "done"
        text = io.StringIO()
        writer = csv.DictWriter(text, list(table[0]))
        writer.writeheader()
        writer.writerows(table)
        write_whole(path, text.getvalue().encode())
    print(f"table: {out}; episodes: {episodes_path(out)}")
    if record is not None:
        write_recording(screens, record, task)


def write_recording(screens, path, task):
    """An animated WebP of the screens at the game's resolution with a caption below, one frame per agent step."""
    from PIL import Image, ImageDraw                    # optional: only --record needs it
    frames = []
    for screen, episode, step, reward, measures in screens:
        image = Image.new("L", (screen.shape[1], screen.shape[0] + RECORD_CAPTION))
        image.paste(Image.fromarray(screen, "L"))
        lines = [f"{task} ep {episode} step {step} R {round(reward, 2):g}",
                 "  ".join(f"{m} {v:g}" for m, v in measures.items())]
        ImageDraw.Draw(image).multiline_text((2, screen.shape[0]), "\n".join(lines), fill=255, spacing=1)
        frames.append(image)
    step_ms = round(FRAME_SKIP * 1000 / 35)             # Doom runs 35 tics a second: real-time playback
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=step_ms, loop=0, quality=RECORD_QUALITY)
    episodes = len({s[1] for s in screens})
    kept = ("the first " if len(frames) == RECORD_MAX_STEPS else "") + f"{len(frames)} agent steps"
    print(f"recording: {path} ({kept} of {episodes} episode{'s' * (episodes > 1)}, "
          f"{os.path.getsize(path) / 2 ** 20:.1f} MB)")


# --- Figures 4-6: learning curves from episodes.csv ------------------------
def seed_band(curves, smooth, points):
    """Each (T_i, value) curve's moving average of `smooth`, at `points` common T_i -> grid, mean, lowest, highest."""
    averaged = []
    for episodes in curves:
        k = max(1, min(smooth, len(episodes)))
        averaged.append((episodes[k - 1:, 0], np.convolve(episodes[:, 1], np.ones(k) / k, mode="valid")))
    start, end = max(x[0] for x, _ in averaged), min(x[-1] for x, _ in averaged)
    if start > end:
        raise ValueError("the curves' T_i ranges do not overlap")
    grid = np.linspace(start, end, points)
    ys = np.array([np.interp(grid, x, y) for x, y in averaged])
    return grid, ys.mean(0), ys.min(0), ys.max(0)


def run_config(run_dir):
    """A run folder's config.json, or one line (exit 2) if it cannot be read or is not a run's."""
    try:
        with open(os.path.join(run_dir, CONFIG_FILE)) as f:
            config = json.load(f)
        missing = sorted({"target", "subtasks", "tasks", "seed"} - set(config))
    except (OSError, ValueError, TypeError) as error:   # json's errors are ValueErrors; TypeError: not an object
        fail(f"{run_dir}/{CONFIG_FILE} cannot be read ({type(error).__name__}: {error})")
    if missing:
        fail(f"{run_dir}/{CONFIG_FILE} is not a run's config: it lacks {', '.join(missing)}")
    return config


def episode_rows(run_dir):
    """A run folder's episodes: episodes.csv.gz (a finished run), then episodes.csv (what a later resume wrote)."""
    path, rows = os.path.join(run_dir, EPISODES_FILE), []
    if not os.path.isfile(path) and not os.path.isfile(path + ".gz"):
        fail(f"{path} not found (nor {path}.gz); give run folders")
    try:
        for name, opener in ((path + ".gz", gzip.open), (path, open)):
            if os.path.isfile(name):
                with opener(name, "rt", newline="") as f:
                    rows += list(csv.DictReader(f))
    except (OSError, EOFError, UnicodeDecodeError, csv.Error) as error:   # gzip's BadGzipFile is an OSError
        fail(f"the episodes of {run_dir} cannot be read ({type(error).__name__}: {error})")
    return rows


def plot_runs(run_dirs, out, smooth=PLOT_SMOOTH, points=PLOT_POINTS, tasks=None):
    """A panel per task of `tasks` (default all): its curve measure (moving average) by T_i, a line per kind of run."""
    groups = {}
    for run_dir in run_dirs:
        rows, config = episode_rows(run_dir), run_config(run_dir)
        name = config["target"] + ("+" + "+".join(config["subtasks"]) if config["subtasks"] else " (A3C)")
        if config.get("medkit_bonus") == {t: 0 for t in config["tasks"]} and {"c", "cn"} & set(config["tasks"]):
            name += ", map rewards"
        for task in [t for t in config["tasks"] if tasks is None or t in tasks]:
            curve = TASKS.get(task, {}).get("curve", "reward")      # a run's --task (not defined here): reward
            episodes = sorted((int(r["T_i"]), float(r[curve])) for r in rows if r["task"] == task)
            if len(episodes) >= 2:
                groups.setdefault(task, {}).setdefault(name, []).append((config["seed"], np.array(episodes)))
    if not groups:
        fail("no finished episodes in those runs to plot")
    new_path(out, "--out for the plot")
    os.environ["MPLBACKEND"] = "Agg"                    # files only, no screen
    import matplotlib.pyplot as plt                     # optional: only --plot needs it (parse_args checked it)
    cols = min(2, len(groups))
    rows = (len(groups) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 4 * rows), squeeze=False)
    for ax in axes.flat[len(groups):]:
        ax.set_visible(False)
    for ax, (task, kinds) in zip(axes.flat, groups.items()):
        for name, runs in kinds.items():
            try:
                grid, mean, low, high = seed_band([episodes for _, episodes in runs], smooth, points)
            except ValueError as error:
                fail(f"--plot: {name}, {task}: {error}; plot those seeds apart")
            seeds = ",".join(str(seed) for seed, _ in runs)
            band = " (mean; band: lowest to highest)" if len(runs) > 1 else ""
            line, = ax.plot(grid, mean, label=f"{name}, seed{'s' * (len(runs) > 1)} {seeds}{band}")
            if len(runs) > 1:
                ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_title(f"{TASKS.get(task, {}).get('title', task)} ({task})")
        ax.set_xlabel("agent steps of the task (T_i)")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
        what = "episode length (agent steps)" if TASKS.get(task, {}).get("curve") == "length" else "episode reward"
        ax.set_ylabel(f"{what}, mean of {smooth}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    figure = io.BytesIO()
    fig.savefig(figure, format="png", dpi=100)
    write_whole(out, figure.getvalue())
    print(f"plot: {out}")


# --- Throughput: --benchmark -----------------------------------------------
def play(run, thread_id, task, game, generator, policy):
    """--benchmark's loop without learning: rollouts of random actions, or (policy=True) of the slot's theta'."""
    torch.set_grad_enabled(False)                     # in this thread only
    frames = np.zeros((1, FRAME_STACK, HEIGHT, WIDTH), dtype=np.uint8)
    frames[0], state = game.reset(), zero_state()
    while not run.stop.is_set():
        with run.slots as slot:
            n, done = 0, False
            while not done and n < T_MAX:
                if policy:
                    action, state = run.local[slot].net.act(torch.from_numpy(frames), state, task, generator)
                else:
                    action = int(torch.randint(TASKS[task]["n_actions"], (1,), generator=generator))
                _, done, frame = game.step(action)
                n += 1
                if not done:
                    frames[0, :-1], frames[0, -1] = frames[0, 1:].copy(), frame
            with run.lock:
                run.counters["T"] += n
        if done:
            frames[0], state = game.reset(), zero_state()


def benchmark(args):
    """--benchmark: agent steps/s of the games alone, with the policy acting, training on one thread and on all."""
    config, seconds, results = make_config(args), args.benchmark, {}
    stop_point()
    engines_ready(args)
    print(compiled_path(), flush=True)
    phases = [("env", functools.partial(play, policy=False), config["thread_tasks"]),
              ("act", functools.partial(play, policy=True), config["thread_tasks"]),
              ("train1", actor_learner, config["thread_tasks"][:1]), ("train", actor_learner, config["thread_tasks"])]
    endless = dict(config, thresholds={t: 10 ** 12 for t in config["tasks"]})   # no folder, no thresholds reached
    for name, loop, threads in phases:
        run, window = Training(endless, threads=threads, body=loop, name="benchmark"), {}

        def on_tick():
            if "start" not in window and run.crew.ready >= len(threads):
                time.sleep(1.0)                          # let every game settle before measuring
                window.update(start=time.time(), T=run.counters["T"])
            elif "start" in window and time.time() - window["start"] >= seconds:
                window.update(end=time.time(), T_end=run.counters["T"])
                run.stop.set()

        run_workers(run.crew, on_tick)
        results[name] = (window["T_end"] - window["T"]) / (window["end"] - window["start"])
        print(f"{name:7s} {len(threads):3d} threads: {results[name]:7.0f} agent steps/s "
              f"{results[name] * FRAME_SKIP:8.0f} frames/s", flush=True)
    scaling = results["train"] / (results["train1"] * CORES)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"scaling: train / (train1 x {CORES} cores) = {scaling:.2f}; peak memory {peak:.0f} MB")
    print("benchmark:", *(f"{k}={v:.0f}" for k, v in results.items()), f"steps/s scaling={scaling:.2f}", flush=True)


# --- Command line ----------------------------------------------------------
def number(kind, valid, words):
    """An argparse type: text read by `kind` and accepted by `valid`, or the error 'expected WORDS, got TEXT'."""
    def read(text):
        with contextlib.suppress(ValueError):
            if valid(value := kind(text)):
                return value
        raise argparse.ArgumentTypeError(f"expected {words}, got {text!r}")
    return read


positive_int = number(int, lambda v: v > 0, "a positive integer")
non_negative_int = number(int, lambda v: v >= 0, "an integer >= 0")
positive_float = number(float, lambda v: v > 0 and math.isfinite(v), "a positive number")
non_negative_float = number(float, lambda v: v >= 0 and math.isfinite(v), "a number >= 0")


def parse_args(argv, command_line=False):
    parser = argparse.ArgumentParser(description="Master-Slave Curriculum A3C on ViZDoom.")
    parser.error = fail   # one line and exit status 2, for every bad argument
    parser.set_defaults(command_line=command_line)   # main's own process: it starts an engine cleaner
    parser.add_argument("--target", help=f"master task: {', '.join(TASKS)} or a --task (default battle)")
    parser.add_argument("--subtasks", help="comma-separated slave tasks (default c,cn,s); '' or none: plain A3C")
    parser.add_argument("--task", action="append", default=[], metavar="NAME=PATH.cfg[:SCALE][:pickups=REWARD]",
                        help="define a task from a ViZDoom config (map, buttons, timeout, rewards), reward times "
                             "SCALE (default 1); pickups: items are health or bullet rises, REWARD each; repeatable")
    parser.add_argument("--threads", type=positive_int, help=f"threads ({N_THREADS}); --eval: games at once ({CORES})")
    parser.add_argument("--steps", type=positive_int, help=f"the master's Threshold (default {DEFAULT_STEPS})")
    parser.add_argument("--seed", type=non_negative_int, help="of weights, games, actions, sampled rates (default 1)")
    parser.add_argument("--run-dir", help="default: runs/<target>+<subtasks>-<time>")
    parser.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its checkpoint")
    parser.add_argument("--lr-perception", type=positive_float, help=f"initial eta^p (default {LR_PERCEPTION:g})")
    parser.add_argument("--lr-heads", type=positive_float, help=f"initial eta_i^d of every head (default {LR_HEADS:g})")
    parser.add_argument("--lr-sample", action="store_true", help=f"unset rates ~ LogUniform({LR_LOW:g}, {LR_HIGH:g})")
    parser.add_argument("--map-rewards", action="store_true", help="c and cn: the map's reward, no medkit bonus")
    parser.add_argument("--eval", nargs="+", metavar="CHECKPOINT", help="play trained agents (Table 1)")
    parser.add_argument("--episodes", type=positive_int, default=10, help="episodes per agent for --eval")
    parser.add_argument("--plot", nargs="+", metavar="RUN_DIR", help="draw learning curves (Figures 4-6)")
    parser.add_argument("--out", help="file for --plot (PNG) or --eval (CSV, default evaluation.csv)")
    parser.add_argument("--record", metavar="FILE.webp", help="with --eval of one checkpoint: its episodes as a WebP")
    parser.add_argument("--tensorboard", action="store_true", help="also write the run's curves to RUN/tensorboard/")
    parser.add_argument("--benchmark", type=positive_float, metavar="SECONDS", help="agent steps/s: env, act, train")
    args = parser.parse_args(argv)
    if sum(getattr(args, name, None) is not None for name in COMMANDS) > 1:
        fail(", ".join(f"--{name}" for name in list(COMMANDS)[:-2]) + f" and --{list(COMMANDS)[-2]} are separate "
             f"commands; give one")
    if args.task and (args.eval or args.plot):
        fail("--task defines a task to train; --eval and --plot take the runs' own definitions")
    if "" in (args.run_dir, args.resume, args.out, args.record):
        fail("--run-dir, --resume, --out and --record take a path, not ''")
    if args.threads and args.threads > most_threads():
        fail(f"--threads {args.threads}: at most {most_threads()} can start here ({ENGINE_MB} MB, 4 processes each)")
    if args.record is not None:
        if not args.eval or len(args.eval) != 1:
            fail("--record goes with --eval of one checkpoint")
        if not args.record.lower().endswith(".webp"):
            fail(f"--record writes an animated WebP; name it FILE.webp, not {args.record!r}")
        new_path(args.record, "--record file")
        if not os.access(os.path.dirname(os.path.abspath(args.record)), os.W_OK):
            fail(f"--record {args.record}: its folder is not a folder this process can write in")
        if not optional("PIL.features", "--record", "pillow").check("webp"):
            fail("--record needs a pillow built with WebP (the PyPI wheels are)")
    if args.tensorboard and (args.eval or args.plot or args.benchmark):
        fail("--tensorboard goes with a training run or --resume")
    if args.tensorboard:
        optional("torch.utils.tensorboard", "--tensorboard", "tensorboard")
    if args.plot:
        optional("matplotlib", "--plot", "matplotlib")
    if args.plot and not args.out:
        fail("--plot needs --out FILE.png")
    return args


def most_threads():
    """Most worker threads startable now: ENGINE_MB each of available memory, 4 processes each under RLIMIT_NPROC."""
    processes, free = resource.getrlimit(resource.RLIMIT_NPROC)[0], 2 ** 40   # MB; no bound where it is not known
    with contextlib.suppress(OSError, StopIteration, ValueError), open("/proc/meminfo") as f:   # Linux
        free = int(next(line for line in f if line.startswith("MemAvailable:")).split()[1]) // 1024
    return min(free // ENGINE_MB, processes // 4 if processes >= 0 else 2 ** 40)


def optional(module, option, package):
    """An optional package, imported now, so that a missing one stops with one line before any game starts."""
    try:
        return importlib.import_module(module)
    except ImportError:
        fail(f"{option} needs {package}: pip install {package}")


def parse_tasks(target, subtasks_text, n_threads):
    """Target and subtasks, checked against TASKS and the thread count."""
    if target not in TASKS:
        fail(f"unknown target task {target!r}; choose from {', '.join(TASKS)}")
    text = subtasks_text.strip()
    subtasks = [] if text.lower() in ("", "none") else [s.strip() for s in text.split(",")]
    for s in subtasks:
        if s not in TASKS:
            fail(f"unknown subtask {s!r}; choose from {', '.join(TASKS)} (or none)")
    if target in subtasks:
        fail(f"the target {target!r} cannot also be a subtask")
    if len(set(subtasks)) != len(subtasks):
        fail(f"a subtask is repeated in {subtasks_text!r}")
    if n_threads < 1 + len(subtasks):
        fail(f"--threads {n_threads} is fewer than the {1 + len(subtasks)} tasks; give at least one per task")
    for task in [target] + subtasks:
        if "broken" in TASKS[task]:
            fail(f"task {task!r}: {TASKS[task]['broken']}")
        if task == "battle" and not os.path.isfile(TASKS[task]["wad"] or ""):
            fail("task 'battle' needs scenarios/battle.wad, which is not built; run python scenarios/make_battle.py")
    return subtasks


def parse_task_options(texts):
    """Each --task NAME=PATH.cfg[:SCALE][:pickups=REWARD] defined in TASKS (exit 2 on a bad one) -> definitions."""
    definitions = {}
    for text in texts:
        name, equals, rest = text.partition("=")
        if not equals or not name or not rest:
            fail(f"--task {text!r}: expected NAME=PATH.cfg[:SCALE][:pickups=REWARD]")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            fail(f"--task {text!r}: a NAME of letters, digits, '_', '.' and '-' only")
        if name in BUILT_IN or name in definitions:
            fail(f"--task {name!r}: the name of {'a built-in task' if name in BUILT_IN else 'another --task'}; "
                 f"choose another")
        pickups = None
        if counted := re.fullmatch(r"(.*):pickups=([^:]*)", rest):
            rest = counted.group(1)
            try:
                pickups = non_negative_float(counted.group(2))
            except argparse.ArgumentTypeError:
                fail(f"--task {text!r}: pickups=REWARD takes a number >= 0, not {counted.group(2)!r}")
        path, scale = rest, 1.0
        head, colon, tail = rest.rpartition(":")
        if colon and not tail.lower().endswith(".cfg"):
            try:
                path, scale = head, positive_float(tail)
            except argparse.ArgumentTypeError as error:
                fail(f"--task {text!r}: SCALE: {error}")
        if not os.path.isfile(path) or not os.access(path, os.R_OK):
            fail(f"--task {name!r}: {path} is not a readable file")
        try:
            definitions[name] = define_task(name, path, scale, pickups=pickups)
        except ValueError as error:
            fail(f"--task {name!r}: {error}")
    return definitions


def make_config(args):
    """Every setting of a run: the initial learning rates fixed, or with --lr-sample drawn from the seed (3.4)."""
    target, n_threads = args.target or TARGET, args.threads or N_THREADS
    definitions = parse_task_options(args.task)
    subtasks = parse_tasks(target, ",".join(SUBTASKS) if args.subtasks is None else args.subtasks, n_threads)
    seed = 1 if args.seed is None else args.seed
    steps, tasks = args.steps or DEFAULT_STEPS, [target] + subtasks
    rng = np.random.default_rng(seed)
    lr_p = args.lr_perception or (log_uniform(rng) if args.lr_sample else LR_PERCEPTION)
    lr_heads = {t: args.lr_heads or (log_uniform(rng) if args.lr_sample else LR_HEADS) for t in tasks}
    threads = assign_threads(target, subtasks, n_threads)
    run_dir = args.run_dir or os.path.join(
        "runs", f"{target}+{'+'.join(subtasks) or 'none'}-{time.strftime('%Y%m%d-%H%M%S')}")
    return dict(target=target, subtasks=subtasks, tasks=tasks, threads=n_threads, seed=seed, steps=steps,
                thresholds=thresholds(target, threads, steps), thread_tasks=threads,
                lr_perception=lr_p, lr_heads=lr_heads, lr_sample=args.lr_sample, run_dir=run_dir, resumes=0,
                medkit_bonus={t: 0 if args.map_rewards else TASKS[t].get("medkit_bonus", 0) for t in tasks},
                gamma=GAMMA, rmsprop_alpha=RMS_ALPHA, rmsprop_eps=RMS_EPS, beta=BETA, t_max=T_MAX,
                frame_skip=FRAME_SKIP, frame_stack=FRAME_STACK, input=[HEIGHT, WIDTH], grad_clip=GRAD_CLIP,
                reward_scale={t: TASKS[t]["reward_scale"] for t in tasks}, tensorboard=args.tensorboard,
                task_defs={t: d for t, d in definitions.items() if t in tasks})


def resume(args):
    """--resume: the run continued from its checkpoint, unless it has finished."""
    if training := Training.resume(args):
        training.learn()


# One function a command, taking the parsed arguments; a new mode is an argument of parse_args and an entry here.
COMMANDS = {"eval": evaluation_table, "plot": lambda args: plot_runs(args.plot, args.out), "benchmark": benchmark,
            "resume": resume, "train": lambda args: Training.new(args).learn()}


def main(argv=None):
    """The command line: its one command run; every way it ends is said here once, 0 or an Exit's status and line."""
    SIGNALS.first, SIGNALS.at, SIGNALS.written = None, 0.0, False   # each command hears its own stop
    if argv is None:                          # the command line; a caller's own handlers are left alone
        for s in STOP_SIGNALS:
            signal.signal(s, on_signal)
    try:
        args = parse_args(sys.argv[1:] if argv is None else argv, command_line=argv is None)
        COMMANDS[next((name for name in COMMANDS if getattr(args, name, None) is not None), "train")](args)
        stop_point()                          # a stop no phase looked for (in --plot, say)
        return 0
    except Exit as error:                     # its args alone kept: no traceback holds a run folder's lock
        line, status = error.args
    except OSError as error:                  # a file that no check foresaw (a folder named config.json): which
        line, status = f"error: {error}", 1
    if line:
        print(f"msc_a3c.py: {line}", file=sys.stderr, flush=True)
    return status

if __name__ == "__main__":
    status = main()
    sys.stdout.flush()   # stderr is flushed by every print to it
    os._exit(status)     # not the interpreter's exit, which would tear down a thread left in a stalled start under it
