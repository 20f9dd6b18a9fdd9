"""Master-Slave Curriculum A3C: a one-file reference implementation.

Paper: "Master-Slave Curriculum Design for Reinforcement Learning" (IJCAI 2018).
A master agent (the target task) and slave agents (subtasks with their own action
spaces) are trained at once by asynchronous advantage actor-critic (A3C) threads that
share one perception network (a four-layer CNN and an LSTM) and each own a decision
network. Read it beside the paper: sections follow the paper's order and every
equation is cited by number next to the line that computes it.

    python msc_a3c.py --target battle --subtasks c,cn,s      # train (Algorithm 1)
    python msc_a3c.py --eval RUN/checkpoint.pt --episodes 100 # evaluate (4.5)
"""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one intra-op thread per worker (set before torch loads)

import argparse
import collections
import csv
import json
import math
import signal
import sys
import threading
import time
import types

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
SCENARIOS = os.path.join(HERE, "scenarios")

# ---------------------------------------------------------------------------
# Settings (paper 4.1 unless said otherwise)
# ---------------------------------------------------------------------------
GAMMA = 0.99            # discount factor
RMS_ALPHA = 0.99        # RMSProp decay, eq. (5)
RMS_EPS = 0.1           # RMSProp epsilon, inside the square root of eq. (6)
BETA = 0.01             # entropy regularisation strength, eq. (2)
N_THREADS = 16
T_MAX = 20              # agent steps per rollout
FRAME_SKIP = 4          # m: game frames (tics) per agent step
LR_LOW, LR_HIGH = 1e-4, 1e-2   # LogUniform range of the initial learning rates (3.4)
LR_FINAL = 1e-4                # every rate is annealed linearly to this (3.4)

FRAME_STACK = 4                # input: the last four frames (3.3)
HEIGHT = WIDTH = 40            # 160x120 grey screen subsampled by (3, 4)
CONV_CHANNELS = 32
LSTM_SIZE = 256
GRAD_CLIP = 40.0               # global norm of one rollout's gradient (a choice; see README)
STATUS_SECONDS = 10
CHECKPOINT_SECONDS = 300
REWARD_WINDOW = 20             # episodes in the status line's mean reward
CSV_FIELDS = ["wall_time", "task", "thread", "T", "T_i", "reward", "length", "health", "kills", "items"]


def fail(message):
    """Bad input: one line on stderr and exit status 2, before any work starts."""
    print(f"msc_a3c.py: error: {message}", file=sys.stderr)
    sys.exit(2)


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
    """A loss whose descent is the ascent of eq. (2)-(3) plus the descent of eq. (4), summed over a rollout."""
    log_pi = F.log_softmax(logits, dim=1)
    entropy = -(log_pi.exp() * log_pi).sum(1)                          # H(pi(s_t))
    advantage = returns - values.detach()                              # R_t - V(s_t), a constant for the actor
    log_pi_a = log_pi.gather(1, actions[:, None])[:, 0]                # log pi(a_t | s_t)
    policy_loss = -(log_pi_a * advantage).sum() - beta * entropy.sum()  # eq. (2), (3)
    value_loss = 0.5 * (returns - values).pow(2).sum()                 # eq. (4)
    return policy_loss + value_loss


# ---------------------------------------------------------------------------
# 3.2 Curriculum design: the target task and its subtasks (tasks of 4.1)
# ---------------------------------------------------------------------------
# wad: a map shipped with ViZDoom (found under vizdoom.scenarios_path) or, for battle,
# the project's own. Buttons and timeouts live in each scenarios/<task>.cfg; n_actions
# repeats the button count so a model can be built without starting a game.
TASKS = {
    "battle": dict(title="Battle", cfg="battle.cfg", wad=os.path.join(SCENARIOS, "battle.wad"),
                   maps=tuple(f"MAP{i:02d}" for i in range(1, 9)), n_actions=6, reward_scale=1.0,
                   measures=("health", "kills", "items")),
    "c": dict(title="Collect Medkits", cfg="c.cfg", wad="health_gathering.wad",
              maps=("MAP01",), n_actions=3, reward_scale=0.01, measures=("health",)),
    "cn": dict(title="Collect Medkits and Navigate", cfg="cn.cfg", wad="health_gathering_supreme.wad",
               maps=("MAP01",), n_actions=3, reward_scale=0.01, measures=("health",)),
    "s": dict(title="Shoot", cfg="s.cfg", wad="basic.wad",
              maps=("MAP01",), n_actions=6, reward_scale=0.01, measures=("kills",)),
}
MEASURE_VARIABLES = {"health": "HEALTH", "kills": "KILLCOUNT", "items": "ITEMCOUNT"}


def wad_path(task):
    """Where the task's map is: ViZDoom's scenarios folder, or the project's own file."""
    wad = TASKS[task]["wad"]
    if os.path.isabs(wad):
        return wad
    import vizdoom
    return os.path.join(vizdoom.scenarios_path, wad)


def preprocess(screen):
    """A 120x160 grey screen to the network's 40x40 input, by striding (no copy until stacked)."""
    return screen[::3, ::4]


class DoomTask:
    """One ViZDoom game playing one task; an agent step repeats the action for m tics."""

    def __init__(self, task, seed):
        import vizdoom as vzd
        self.vzd, self.spec = vzd, TASKS[task]
        self.rng = np.random.default_rng(seed)
        game = vzd.DoomGame()
        game.load_config(os.path.join(SCENARIOS, self.spec["cfg"]))
        game.set_doom_scenario_path(wad_path(task))
        game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
        game.set_screen_format(vzd.ScreenFormat.GRAY8)
        game.set_window_visible(False)
        game.set_sound_enabled(False)
        game.set_seed(int(seed) % (2 ** 31))
        game.init()
        self.game = game
        self.buttons = np.eye(game.get_available_buttons_size(), dtype=np.uint8).tolist()
        self.variables = {m: getattr(vzd.GameVariable, MEASURE_VARIABLES[m]) for m in self.spec["measures"]}

    def reset(self):
        """Start an episode (on a randomly chosen map name, for random starts) and return its first frame."""
        maps = self.spec["maps"]
        if len(maps) > 1:
            self.game.set_doom_map(maps[self.rng.integers(len(maps))])
        self.game.new_episode()
        return preprocess(self.game.get_state().screen_buffer)

    def step(self, action):
        """Play one agent step: (reward, done, next frame or None when done)."""
        reward = self.game.make_action(self.buttons[action], FRAME_SKIP)
        if self.game.is_episode_finished():
            return reward, True, None
        return reward, False, preprocess(self.game.get_state().screen_buffer)

    def measures(self):
        """The task's measures at this moment (health, kills, items where they apply)."""
        return {m: self.game.get_game_variable(v) for m, v in self.variables.items()}

    def close(self):
        self.game.close()


# ---------------------------------------------------------------------------
# 3.3 Architecture design (Figure 2)
# ---------------------------------------------------------------------------
class MasterSlaveNet(nn.Module):
    """Figure 2: a shared perception network (four-layer CNN, then LSTM) and k decision networks."""

    def __init__(self, action_sizes):
        super().__init__()
        layers, channels = [], FRAME_STACK
        for _ in range(4):
            layers += [nn.Conv2d(channels, CONV_CHANNELS, 3, stride=2, padding=1), nn.ELU()]
            channels = CONV_CHANNELS
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        side = HEIGHT
        for _ in range(4):
            side = (side + 1) // 2
        self.lstm = nn.LSTMCell(CONV_CHANNELS * side * side, LSTM_SIZE)
        # One decision network per task: policy logits over its own actions, then the value.
        self.heads = nn.ModuleDict({t: nn.Linear(LSTM_SIZE, n + 1) for t, n in action_sizes.items()})
        with torch.no_grad():
            for head in self.heads.values():
                head.weight[:-1].mul_(0.01)   # near-uniform initial policy
                head.bias.zero_()

    def perception(self):
        return list(self.cnn.parameters()) + list(self.lstm.parameters())

    def perceive(self, frames, state):
        """Frames (B, 4, H, W) uint8 and an LSTM state for each row -> the next LSTM state."""
        return self.lstm(self.cnn(frames.float().div_(255.0)), state)

    def decide(self, h, task):
        """Decision network of `task`: (policy logits, value)."""
        out = self.heads[task](h)
        return out[:, :-1], out[:, -1]


def flatten_into(params):
    """Make `params` views of one new contiguous vector, so syncs and updates are single tensor ops."""
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    offset = 0
    for p in params:
        p.data = flat[offset:offset + p.numel()].view_as(p)
        offset += p.numel()
    return flat


def parameter_groups(net):
    """The networks of section 3.4, each as one flat vector: 'perception' and one per task head."""
    groups = {"perception": flatten_into(net.perception())}
    for task, head in net.heads.items():
        groups[task] = flatten_into(list(head.parameters()))
    return groups


# ---------------------------------------------------------------------------
# 3.4 Asynchronous learning strategy
# ---------------------------------------------------------------------------
class SharedRMSProp:
    """Non-centred RMSProp of eq. (5)-(6); its statistics g are shared by all threads, lock-free."""

    def __init__(self, params, alpha=RMS_ALPHA, eps=RMS_EPS):
        self.params, self.alpha, self.eps = list(params), alpha, eps
        self.g = [torch.zeros_like(p) for p in self.params]

    def step(self, grads, lr):
        for theta, g, d in zip(self.params, self.g, grads):
            g.mul_(self.alpha).addcmul_(d, d, value=1.0 - self.alpha)   # eq. (5)
            theta.addcdiv_(d, g.add(self.eps).sqrt_(), value=-lr)       # eq. (6)


def anneal(initial, counter, threshold, final=LR_FINAL):
    """Section 3.4: a rate annealed linearly from `initial` to `final` as counter goes 0 -> threshold."""
    progress = min(max(counter / threshold, 0.0), 1.0)
    return initial + (final - initial) * progress


def log_uniform(rng, low=LR_LOW, high=LR_HIGH):
    """Section 3.4: an initial learning rate from LogUniform(low, high)."""
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def assign_threads(target, subtasks, n_threads):
    """Section 3.4: the master gets half the threads, the slaves share the rest as evenly as possible."""
    if not subtasks:
        return [target] * n_threads
    n_master = min((n_threads + 1) // 2, n_threads - len(subtasks))
    rest = n_threads - n_master
    return [target] * n_master + [subtasks[j % len(subtasks)] for j in range(rest)]


def thresholds(target, threads, master_steps):
    """Threshold_i of Algorithm 1: the master's is --steps; a slave's scales with its share of threads."""
    n_master = threads.count(target)
    return {task: master_steps * threads.count(task) // n_master for task in dict.fromkeys(threads)}


# ---------------------------------------------------------------------------
# Algorithm 1: Master-Slave Curriculum Learning (one worker thread)
# ---------------------------------------------------------------------------
def worker(run, thread_id, task):
    """One asynchronous actor-learner of Algorithm 1 playing `task` until T_i passes Threshold_i."""
    torch.set_num_threads(1)
    seed = run.config["seed"] * 1000 + thread_id + 1000003 * run.config["resumes"]
    generator = torch.Generator().manual_seed(seed)
    env = run.make_env(task, seed)
    local = MasterSlaveNet({task: TASKS[task]["n_actions"]})              # thread-specific theta'
    local_flat = parameter_groups(local)
    local_params = local.perception() + list(local.heads[task].parameters())
    sizes = [local_flat["perception"].numel(), local_flat[task].numel()]
    shared, scale = run.shared, TASKS[task]["reward_scale"]
    frames_buf = np.zeros((T_MAX, FRAME_STACK, HEIGHT, WIDTH), dtype=np.uint8)
    actions = np.zeros(T_MAX, dtype=np.int64)
    rewards = np.zeros(T_MAX, dtype=np.float32)
    stack = np.empty((FRAME_STACK, HEIGHT, WIDTH), dtype=np.uint8)

    def new_episode():
        stack[:] = env.reset()
        zero = torch.zeros(1, LSTM_SIZE)
        return (zero, zero.clone()), 0.0, 0

    state, episode_reward, episode_length = new_episode()
    try:
        while run.counters[task] <= run.thresholds[task] and not run.stop.is_set():
            local_flat["perception"].copy_(shared["perception"])      # synchronise theta^p' = theta^p
            local_flat[task].copy_(shared[task])                      # and theta_i^d' = theta_i^d
            start_state, done, n = state, False, 0
            with torch.no_grad():
                while not done and n < T_MAX:                         # "until terminal s_t or t - t_start == t_max"
                    frames_buf[n] = stack
                    state = local.perceive(torch.from_numpy(frames_buf[n:n + 1]), state)
                    logits, _ = local.decide(state[0], task)
                    actions[n] = torch.multinomial(F.softmax(logits, 1), 1, generator=generator).item()
                    reward, done, frame = env.step(int(actions[n]))
                    rewards[n] = reward * scale
                    episode_reward += reward
                    n += 1
                    if not done:
                        stack[:-1] = stack[1:]
                        stack[-1] = frame
                if done:
                    bootstrap = 0.0                                   # R = 0 for terminal s_t
                else:                                                 # R = V(s_t; theta^p', theta_i^d')
                    h, _ = local.perceive(torch.from_numpy(stack[None]), state)
                    bootstrap = local.decide(h, task)[1].item()
            returns = torch.from_numpy(n_step_returns(rewards[:n], bootstrap))
            # Recompute the rollout with gradients: the CNN on all n frames at once, the LSTM
            # unrolled from the state saved at t_start. Same theta' throughout, so same gradient.
            features = local.cnn(torch.from_numpy(frames_buf[:n]).float().div_(255.0))
            h, c = start_state
            hs = []
            for t in range(n):
                h, c = local.lstm(features[t:t + 1], (h, c))
                hs.append(h)
            logits, values = local.decide(torch.cat(hs), task)
            loss = a3c_loss(logits, values, torch.from_numpy(actions[:n]), returns)
            grads = torch.autograd.grad(loss, local_params)
            flat = torch.cat([g.reshape(-1) for g in grads])
            norm = flat.norm().item()
            if not math.isfinite(norm):
                run.bad_updates[task] += 1
            else:
                if norm > GRAD_CLIP:
                    flat.mul_(GRAD_CLIP / norm)
                d_perception, d_head = flat.split(sizes)
                with run.lock:
                    run.counters["T"] += n                            # Algorithm 1: T <- T + 1 per step
                    run.counters[task] += n                           # and T_i <- T_i + 1
                    T, T_i = run.counters["T"], run.counters[task]
                eta_p = anneal(run.config["lr_perception"], T, run.total_steps)
                eta_i = anneal(run.config["lr_heads"][task], T_i, run.thresholds[task])
                run.optimizers["perception"].step([d_perception], eta_p)   # asynchronous update of theta^p
                run.optimizers[task].step([d_head], eta_i)                 # and of theta_i^d
            episode_length += n
            if done:
                run.log_episode(task, thread_id, episode_reward, episode_length, env.measures())
                state, episode_reward, episode_length = new_episode()
    except BaseException as error:                                    # noqa: BLE001 - reported by main
        run.errors.append(f"thread {thread_id} ({task}): {type(error).__name__}: {error}")
        run.stop.set()
    finally:
        env.close()


# ---------------------------------------------------------------------------
# The run: shared weights, counters, logs and checkpoints
# ---------------------------------------------------------------------------
def build_shared(tasks, seed):
    """The global shared network (theta^p, theta_1^d .. theta_k^d) and one RMSProp per network."""
    torch.manual_seed(seed)
    net = MasterSlaveNet({t: TASKS[t]["n_actions"] for t in tasks})
    shared = parameter_groups(net)
    optimizers = {name: SharedRMSProp([flat]) for name, flat in shared.items()}
    return net, shared, optimizers


def save_checkpoint(run):
    """Model, RMSProp statistics and counters, written to a temporary file and renamed."""
    with run.lock:
        counters = dict(run.counters)
    state = {"config": run.config, "counters": counters,
             "params": {k: v.clone() for k, v in run.shared.items()},
             "rmsprop_g": {k: o.g[0].clone() for k, o in run.optimizers.items()}}
    path = os.path.join(run.dir, "checkpoint.pt")
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path):
    """A checkpoint written by save_checkpoint, or a one-line error (exit 2) if it is not one."""
    if not os.path.isfile(path):
        fail(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        state["config"]["target"], state["params"]["perception"]
    except Exception as error:  # noqa: BLE001 - any unreadable file is the same user error
        fail(f"not a readable msc_a3c checkpoint: {path} ({type(error).__name__})")
    return state


def status_line(run, started, last):
    """Elapsed time, T, speed, and per task T_i, learning rate and mean reward of recent episodes."""
    now = time.time()
    with run.lock:
        counters = dict(run.counters)
    rate = (counters["T"] - last[1]) / max(now - last[0], 1e-9)
    parts = [f"[{now - started:7.0f}s] T={counters['T']} {rate:.0f} steps/s {rate * FRAME_SKIP:.0f} frames/s"]
    for task in run.config["tasks"]:
        recent = run.recent[task]
        mean = f"{np.mean(recent):.1f}" if recent else "-"
        lr = anneal(run.config["lr_heads"][task], counters[task], run.thresholds[task])
        bad = f" bad={run.bad_updates[task]}" if run.bad_updates[task] else ""
        parts.append(f"{task}: T_i={counters[task]} lr={lr:.2e} R={mean}{bad}")
    return " | ".join(parts), (now, counters["T"])


def train(config, make_env=DoomTask, resume_state=None, quiet=False):
    """Algorithm 1: start the workers, report, checkpoint, and return the final counters."""
    tasks = config["tasks"]
    threads = assign_threads(config["target"], config["subtasks"], config["threads"])
    net, shared, optimizers = build_shared(tasks, config["seed"])
    counters = {"T": 0, **{t: 0 for t in tasks}}
    if resume_state is not None:
        for name, flat in shared.items():
            flat.copy_(resume_state["params"][name])
            optimizers[name].g[0].copy_(resume_state["rmsprop_g"][name])
        counters.update(resume_state["counters"])
    run = types.SimpleNamespace(
        config=config, dir=config["run_dir"], make_env=make_env, shared=shared, optimizers=optimizers,
        counters=counters, thresholds=config["thresholds"], total_steps=sum(config["thresholds"].values()),
        lock=threading.Lock(), stop=threading.Event(), errors=[],
        recent={t: collections.deque(maxlen=REWARD_WINDOW) for t in tasks},
        bad_updates=collections.Counter())
    csv_path = os.path.join(run.dir, "episodes.csv")
    new_file = not os.path.exists(csv_path)
    csv_file = open(csv_path, "a", newline="")
    writer = csv.DictWriter(csv_file, CSV_FIELDS)
    if new_file:
        writer.writeheader()
    started = time.time()

    def log_episode(task, thread_id, reward, length, measures):
        with run.lock:
            row = dict(wall_time=f"{time.time() - started:.1f}", task=task, thread=thread_id,
                       T=run.counters["T"], T_i=run.counters[task], reward=reward, length=length, **measures)
            writer.writerow(row)
            csv_file.flush()
            run.recent[task].append(reward)

    run.log_episode = log_episode
    workers = [threading.Thread(target=worker, args=(run, i, task), daemon=True, name=f"worker-{i}-{task}")
               for i, task in enumerate(threads)]
    for w in workers:
        w.start()
    last_status, last_checkpoint = (started, counters["T"]), started
    try:
        while any(w.is_alive() for w in workers):
            time.sleep(0.25)
            now = time.time()
            if now - last_status[0] >= STATUS_SECONDS:
                line, last_status = status_line(run, started, last_status)
                if not quiet:
                    print(line, flush=True)
            if now - last_checkpoint >= CHECKPOINT_SECONDS:
                save_checkpoint(run)
                last_checkpoint = now
    finally:
        run.stop.set()
        for w in workers:
            w.join()
        path = save_checkpoint(run)
        csv_file.close()
    if run.errors:
        raise RuntimeError("; ".join(run.errors))
    if not quiet:
        print(status_line(run, started, (started, 0))[0].replace(" steps/s", " steps/s (mean)"), flush=True)
        print(f"checkpoint: {path}", flush=True)
    return dict(run.counters)


# ---------------------------------------------------------------------------
# 4.5 Evaluation: play a trained agent on its target task
# ---------------------------------------------------------------------------
def evaluate(state, episodes, seed, make_env=DoomTask):
    """Play the checkpoint's target task for `episodes` episodes; return reward and measures per episode."""
    config = state["config"]
    task = config["target"]
    net = MasterSlaveNet({t: TASKS[t]["n_actions"] for t in config["tasks"]})
    groups = parameter_groups(net)
    for name, flat in groups.items():
        flat.copy_(state["params"][name])
    env = make_env(task, seed)
    generator = torch.Generator().manual_seed(seed)
    results = []
    stack = np.empty((FRAME_STACK, HEIGHT, WIDTH), dtype=np.uint8)
    try:
        with torch.no_grad():
            for _ in range(episodes):
                stack[:] = env.reset()
                h = torch.zeros(1, LSTM_SIZE)
                hc, total, done = (h, h.clone()), 0.0, False
                while not done:
                    hc = net.perceive(torch.from_numpy(stack[None]), hc)
                    logits, _ = net.decide(hc[0], task)
                    action = torch.multinomial(F.softmax(logits, 1), 1, generator=generator).item()
                    reward, done, frame = env.step(action)
                    total += reward
                    if not done:
                        stack[:-1] = stack[1:]
                        stack[-1] = frame
                results.append({"reward": total, **env.measures()})
    finally:
        env.close()
    return results


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------
def positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def positive_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def parse_args(argv):
    parser = argparse.ArgumentParser(description="Master-Slave Curriculum A3C on ViZDoom.")
    parser.error = fail   # one line and exit status 2, for every bad argument
    parser.add_argument("--target", default="battle", help=f"master task: one of {', '.join(TASKS)}")
    parser.add_argument("--subtasks", default="c,cn,s", help="comma-separated slave tasks; '' or none = plain A3C")
    parser.add_argument("--threads", type=positive_int, default=N_THREADS)
    parser.add_argument("--steps", type=positive_int, default=10_000_000, help="master's Threshold (agent steps)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--run-dir", help="default: runs/<target>+<subtasks>-<time>")
    parser.add_argument("--lr-perception", type=positive_float, help="fix eta^p instead of sampling it")
    parser.add_argument("--lr-heads", type=positive_float, help="fix every eta_i^d instead of sampling")
    parser.add_argument("--eval", metavar="CHECKPOINT", help="play a trained agent instead of training")
    parser.add_argument("--episodes", type=positive_int, default=10, help="episodes for --eval")
    return parser.parse_args(argv)


def parse_tasks(args):
    """Target and subtasks, checked against TASKS and the thread count."""
    if args.target not in TASKS:
        fail(f"unknown target task {args.target!r}; choose from {', '.join(TASKS)}")
    text = args.subtasks.strip()
    subtasks = [] if text.lower() in ("", "none") else [s.strip() for s in text.split(",")]
    for s in subtasks:
        if s not in TASKS:
            fail(f"unknown subtask {s!r}; choose from {', '.join(TASKS)} (or none)")
    if args.target in subtasks:
        fail(f"the target {args.target!r} cannot also be a subtask")
    if len(set(subtasks)) != len(subtasks):
        fail(f"a subtask is repeated in {args.subtasks!r}")
    if args.threads < 1 + len(subtasks):
        fail(f"--threads {args.threads} is fewer than the {1 + len(subtasks)} tasks; give at least one per task")
    for task in [args.target] + subtasks:
        if not os.path.isfile(os.path.join(SCENARIOS, TASKS[task]["cfg"])):
            fail(f"scenarios/{TASKS[task]['cfg']} is missing")
        if os.path.isabs(TASKS[task]["wad"]) and not os.path.isfile(TASKS[task]["wad"]):
            fail(f"task {task!r} needs {os.path.relpath(TASKS[task]['wad'], HERE)}, which is not built; "
                 f"run python scenarios/make_battle.py")
    return subtasks


def make_config(args, subtasks):
    """Every setting of a run, with the initial learning rates drawn from the run's seed (3.4)."""
    tasks = [args.target] + subtasks
    rng = np.random.default_rng(args.seed)
    lr_p = args.lr_perception or log_uniform(rng)
    lr_heads = {t: args.lr_heads or log_uniform(rng) for t in tasks}
    threads = assign_threads(args.target, subtasks, args.threads)
    run_dir = args.run_dir or os.path.join(
        "runs", f"{args.target}+{'+'.join(subtasks) or 'none'}-{time.strftime('%Y%m%d-%H%M%S')}")
    return dict(target=args.target, subtasks=subtasks, tasks=tasks, threads=args.threads, seed=args.seed,
                steps=args.steps, thresholds=thresholds(args.target, threads, args.steps),
                thread_tasks=threads, lr_perception=lr_p, lr_heads=lr_heads, run_dir=run_dir, resumes=0,
                gamma=GAMMA, rmsprop_alpha=RMS_ALPHA, rmsprop_eps=RMS_EPS, beta=BETA, t_max=T_MAX,
                frame_skip=FRAME_SKIP, frame_stack=FRAME_STACK, input=[HEIGHT, WIDTH], grad_clip=GRAD_CLIP,
                reward_scale={t: TASKS[t]["reward_scale"] for t in tasks})


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.eval:
        state = load_checkpoint(args.eval)
        results = evaluate(state, args.episodes, args.seed)
        task = state["config"]["target"]
        print(f"{TASKS[task]['title']} ({args.episodes} episodes, {args.eval}):")
        for key in ["reward"] + list(TASKS[task]["measures"]):
            values = np.array([r[key] for r in results], dtype=float)
            label = {"kills": "Frag", "items": "Items"}.get(key, key)
            print(f"  {label}: {values.mean():.2f} +- {values.std():.2f}")
        return 0
    subtasks = parse_tasks(args)
    config = make_config(args, subtasks)
    if os.path.exists(config["run_dir"]):
        fail(f"run folder {config['run_dir']} exists; choose another --run-dir")
    os.makedirs(config["run_dir"])
    with open(os.path.join(config["run_dir"], "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    print(f"run folder: {config['run_dir']}  threads: {dict(collections.Counter(config['thread_tasks']))}  "
          f"eta^p={config['lr_perception']:.2e}  "
          + " ".join(f"eta_{t}={lr:.2e}" for t, lr in config["lr_heads"].items()), flush=True)
    train(config)
    return 0


if __name__ == "__main__":
    sys.exit(main())
