"""Peer baseline: pomdp_py's POMCP on RockSample, with the rules made the same as ours.

This file is not part of the dbelief package and does not import it.  It runs in a
scratch virtual environment that holds only pomdp_py (no torch):

    python -m venv /tmp/ppvenv && /tmp/ppvenv/bin/pip install pomdp-py==1.3.5.1
    /tmp/ppvenv/bin/python docs/results_rocksample/peer/pomdp_py_rocksample.py --instance 7_8 --minutes 10
    /tmp/ppvenv/bin/python docs/results_rocksample/peer/pomdp_py_rocksample.py --instance 11_11 --minutes 10

It writes docs/results_rocksample/peer/pomdp_py_<instance>.json (rewritten after every
episode, so a run that is stopped early still leaves its finished episodes on disk).

What it does
------------
* Builds the RockSample instance of our rules (docs/model.md §9, see RULE_DIFFERENCES below) out
  of pomdp_py's own rocksample classes (pomdp_py.problems.rocksample.rocksample_problem,
  the pure-Python module): its state, action, observation and transition classes are
  used as they are; the reward model and the rollout/policy model are subclassed here
  to remove the rule differences.  No pomdp_py file is edited.
* Plans with pomdp_py.POMCP and the settings of that example's main():
  num_sims=10000 simulations per decision (a count, not a planning time),
  max_depth=30, discount_factor=0.95, exploration_const=5, num_visits_init=1,
  rollout_policy = the agent's policy model (uniform random over the actions that the
  policy model lists for the state: every action except moves off the grid).
* Episode i is seeded with random.seed(i) (the true rock types, the belief particles if
  sampled, and every random draw of pomdp_py come from Python's `random`).  The script
  re-executes itself with PYTHONHASHSEED=0 so that set/dict orders inside pomdp_py do
  not change between runs.
* Runs whole episodes, one after the other in this one process, while the time left in
  --minutes is at least the mean length of the episodes so far; every started episode
  is kept.  An episode ends when the robot exits East or after 200 steps.
* Discounted return = sum_t 0.95^t r_t with the dbelief rewards.  Seconds per decision =
  POMCP's plan() plus its belief/tree update for that step.
"""

import os
import sys

if os.environ.get("PYTHONHASHSEED") != "0":
    # Fixed string hashing, so that the iteration order of pomdp_py's sets and dicts
    # (keyed by action names and rock-type strings) is the same in every run.
    env = dict(os.environ, PYTHONHASHSEED="0", OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    os.execve(sys.executable, [sys.executable] + sys.argv, env)

import argparse
import contextlib
import io
import itertools
import json
import math
import platform
import random
import subprocess
import time
from importlib import metadata

import pomdp_py
from pomdp_py.problems.rocksample import rocksample_problem as rs

HERE = os.path.dirname(os.path.abspath(__file__))

GAMMA = 0.95
MAX_STEPS = 200
HALF_EFFICIENCY_DIST = 20

# dbelief instances: grid size n, start cell, rock cells in rock-id order, (x, y) with
# x growing East and y growing North.
INSTANCES = {
    "7_8": dict(n=7, start=(0, 3),
                rocks=[(2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6)],
                published=dict(source="Silver & Veness 2010, Table 1, POMCP",
                               discounted_return=20.71, se=0.21)),
    "11_11": dict(n=11, start=(0, 5),
                  rocks=[(0, 3), (0, 7), (1, 8), (2, 4), (3, 3), (3, 8), (4, 3), (5, 8),
                         (6, 1), (9, 3), (9, 9)],
                  published=dict(source="Silver & Veness 2010, Table 1, POMCP",
                                 discounted_return=20.01, se=0.23)),
}

# pomdp_py's documented POMCP settings (rocksample_problem.main in pomdp_py 1.3.5.1).
POMCP_SETTINGS = dict(num_sims=10000, max_depth=30, discount_factor=0.95,
                      exploration_const=5, num_visits_init=1)


def move_with_motion(motion):
    """pomdp_py's move action whose displacement is `motion` (chosen by vector, not by
    name: in the pure-Python module the action named NORTH moves y-1)."""
    for a in (rs.MoveNorth, rs.MoveEast, rs.MoveSouth, rs.MoveWest):
        if tuple(a.motion) == tuple(motion):
            return a
    raise ValueError(motion)


# dbelief's moves: North is y+1, South is y-1.
OURS_NORTH = move_with_motion((0, 1))   # pomdp_py's "move-SOUTH"
OURS_EAST = move_with_motion((1, 0))
OURS_SOUTH = move_with_motion((0, -1))  # pomdp_py's "move-NORTH"
OURS_WEST = move_with_motion((-1, 0))
OURS_NAMES = {OURS_NORTH.name: "North", OURS_EAST.name: "East",
              OURS_SOUTH.name: "South", OURS_WEST.name: "West"}


def off_grid(n, position, motion):
    """True for a move that would leave the grid anywhere but through the East edge."""
    x, y = position[0] + motion[0], position[1] + motion[1]
    if x == n:  # the exit column
        return False
    return not (0 <= x < n and 0 <= y < n)


class SpecRewardModel(rs.RSRewardModel):
    """pomdp_py's RockSample rewards plus the two dbelief penalties it lacks:
    -100 for a move off the grid North, South or West, -100 for Sample on a cell
    without a rock.  Everything else (+-10 for Sample on a rock, +10 for the exit,
    0 once terminal) is left to pomdp_py's model."""

    def __init__(self, n, rock_locs, in_exit_area):
        super().__init__(rock_locs, in_exit_area)
        self._n_grid = n

    def sample(self, state, action, next_state, normalized=False, **kwargs):
        if state.terminal:
            return 0
        if isinstance(action, rs.SampleAction) and state.position not in self._rock_locs:
            return -100
        if isinstance(action, rs.MoveAction) and off_grid(self._n_grid, state.position,
                                                          action.motion):
            return -100
        return super().sample(state, action, next_state, normalized=normalized, **kwargs)


class OrderedPolicyModel(rs.RSPolicyModel):
    """pomdp_py's RockSample policy/rollout model with a fixed action order.

    pomdp_py lists its actions from a Python set, so their order (which only breaks ties
    in UCB and argmax) depends on the hash seed; here it is dbelief's order North, East,
    South, West, Sample, Check_0..Check_k-1.  As in pomdp_py, when a state is given the
    moves that leave the grid (not the East exit) are left out, unless prune=False.
    The rollout draws uniformly from that list, as pomdp_py's does."""

    def __init__(self, n, k, prune=True):
        super().__init__(n, k)
        self._n_grid = n
        self._prune = prune
        self._legal = {}
        self._ordered = ([OURS_NORTH, OURS_EAST, OURS_SOUTH, OURS_WEST, rs.SampleAction()]
                         + [rs.CheckAction(i) for i in range(k)])

    def get_all_actions(self, **kwargs):
        state = kwargs.get("state", None)
        if state is None or not self._prune:
            return list(self._ordered)
        legal = self._legal.get(state.position)
        if legal is None:  # the list depends on the cell only; kept per cell
            legal = [a for a in self._ordered
                     if not (isinstance(a, rs.MoveAction)
                             and off_grid(self._n_grid, state.position, a.motion))]
            self._legal[state.position] = legal
        return list(legal)

    def sample(self, state, normalized=False, **kwargs):
        return random.choice(self.get_all_actions(state=state))

    def rollout(self, state, history=None):
        return random.choice(self.get_all_actions(state=state))


def exact_prior(position, k, bad_rocks=()):
    """One particle per rock configuration: the uniform start belief, exactly.
    Rocks in bad_rocks (already sampled) are fixed to bad."""
    particles = []
    for combo in itertools.product((rs.RockType.GOOD, rs.RockType.BAD), repeat=k):
        types = list(combo)
        for r in bad_rocks:
            types[r] = rs.RockType.BAD
        particles.append(rs.State(tuple(position), tuple(types), False))
    if bad_rocks:  # drop the duplicates the fixing made
        particles = list(dict.fromkeys(particles))
    return pomdp_py.Particles(particles)


def build(inst, init_belief_kind, rules, prune):
    n = inst["n"]
    k = len(inst["rocks"])
    rock_locs = {tuple(p): i for i, p in enumerate(inst["rocks"])}

    def in_exit_area(pos):
        return pos[0] == n

    rocktypes = tuple(rs.RockType.random() for _ in range(k))
    init_state = rs.State(tuple(inst["start"]), rocktypes, False)
    if init_belief_kind == "exact":
        belief = exact_prior(inst["start"], k)
    else:  # pomdp_py's example: 200 particles drawn from the uniform prior
        belief = rs.init_particles_belief(k, 200, init_state, belief="uniform")

    if rules == "spec":
        agent_R = SpecRewardModel(n, rock_locs, in_exit_area)
    else:
        agent_R = rs.RSRewardModel(rock_locs, in_exit_area)
    agent = pomdp_py.Agent(
        belief,
        OrderedPolicyModel(n, k, prune=prune),
        rs.RSTransitionModel(n, rock_locs, in_exit_area),
        rs.RSObservationModel(rock_locs, half_efficiency_dist=HALF_EFFICIENCY_DIST),
        agent_R,
    )
    env = pomdp_py.Environment(init_state, rs.RSTransitionModel(n, rock_locs, in_exit_area),
                               SpecRewardModel(n, rock_locs, in_exit_area))
    scorers = dict(spec=SpecRewardModel(n, rock_locs, in_exit_area),
                   native=rs.RSRewardModel(rock_locs, in_exit_area))
    return agent, env, scorers, rock_locs


def run_episode(seed, inst, args):
    random.seed(seed)
    agent, env, scorers, rock_locs = build(inst, args.init_belief, args.rules, args.prune)
    k = len(inst["rocks"])
    planner = pomdp_py.POMCP(rollout_policy=agent.policy_model,
                             **dict(POMCP_SETTINGS, num_sims=args.num_sims))
    ret_spec = ret_native = undisc = 0.0
    disc = 1.0
    decision_s, plan_s, sims = [], [], []
    counts = dict(reinvigorations=0, deprivations=0, deprivation_prior_resets=0,
                  penalties_100=0, exits=0, good_samples=0, bad_samples=0, checks=0)
    init_types = tuple(env.state.rocktypes)
    sampled = set()
    actions = []
    steps = 0
    for t in range(MAX_STEPS):
        t0 = time.perf_counter()
        action = planner.plan(agent)
        t1 = time.perf_counter()
        s = env.state
        env.state_transition(action, execute=True)
        s2 = env.state
        r_spec = scorers["spec"].sample(s, action, s2)
        r_native = scorers["native"].sample(s, action, s2)
        obs = env.provide_observation(agent.observation_model, action)
        prev_belief = agent.belief
        t2 = time.perf_counter()
        agent.update_history(action, obs)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            try:
                planner.update(agent, action, obs)
            except (ValueError, TypeError):
                # pomdp_py raises "Particle deprivation." when the real observation was
                # never simulated below the chosen action.  Fall back on pomdp_py's
                # explicit rejection update of the last root belief; if nothing
                # survives, restart from the prior (sampled rocks fixed to bad).
                counts["deprivations"] += 1
                try:
                    newb = pomdp_py.update_particles_belief(
                        prev_belief, action, obs, agent.observation_model,
                        agent.transition_model)
                except ValueError:
                    counts["deprivation_prior_resets"] += 1
                    newb = exact_prior(s2.position, k, sorted(sampled))
                agent.set_belief(newb)
                agent.tree = None
        t3 = time.perf_counter()
        counts["reinvigorations"] += buf.getvalue().count("Particle reinvigoration")
        decision_s.append((t1 - t0) + (t3 - t2))
        plan_s.append(t1 - t0)
        sims.append(planner.last_num_sims)
        if r_spec == -100:
            counts["penalties_100"] += 1
        if isinstance(action, rs.SampleAction) and s.position in rock_locs:
            counts["good_samples" if r_spec == 10 else "bad_samples"] += 1
            sampled.add(rock_locs[s.position])
        if isinstance(action, rs.CheckAction):
            counts["checks"] += 1
        actions.append(OURS_NAMES.get(action.name, action.name))
        ret_spec += disc * r_spec
        ret_native += disc * r_native
        undisc += r_spec
        disc *= GAMMA
        steps += 1
        if s2.terminal:
            counts["exits"] += 1
            break
    return dict(seed=seed, rocktypes="".join("G" if r == rs.RockType.GOOD else "B"
                                             for r in init_types),
                discounted_return=ret_spec, discounted_return_native_rules=ret_native,
                undiscounted_return=undisc, steps=steps,
                seconds_per_decision=sum(decision_s) / len(decision_s),
                seconds_plan_only=sum(plan_s) / len(plan_s),
                sims_per_decision=sum(sims) / len(sims),
                episode_seconds=sum(decision_s), actions=" ".join(actions), **counts)


def mean_se(xs):
    m = sum(xs) / len(xs)
    if len(xs) < 2:
        return m, float("nan")
    var = sum((x - m) ** 2 for x in xs) / (len(xs) - 1)
    return m, math.sqrt(var / len(xs))


RULE_DIFFERENCES = [
    dict(rule="orientation of North/South",
         pomdp_py="pure-Python module: the action named NORTH moves (0,-1) and SOUTH (0,+1) "
                  "(screen coordinates, print_state draws y=0 at the top); its cythonized "
                  "module uses the opposite signs",
         handling="actions picked by displacement: dbelief North (y+1) is pomdp_py's move-SOUTH, "
                  "dbelief South is move-NORTH; (x, y) cells used unchanged, so rocks and start "
                  "are the same cells; no effect on returns"),
    dict(rule="move off the grid North/South/West",
         pomdp_py="robot stays (position clamped), reward 0; its policy model leaves these "
                  "moves out of the action list for that state, so POMCP never takes them",
         handling="transition already the same (robot stays); reward model subclass gives "
                  "-100; pomdp_py's pruning of these moves kept (its documented rollout "
                  "policy/action set). Effect: none on the environment; the planner is spared "
                  "learning to avoid a -100 action (a dbelief agent would too, quickly), so about "
                  "0; counted as penalties_100 if ever taken"),
    dict(rule="Sample on a cell without a rock",
         pomdp_py="reward 0, nothing changes (comment: 'problem didn't specify penalty')",
         handling="reward model subclass gives -100 (agent model and environment). Cannot be "
                  "left out of the action list without changing pomdp_py's rollout policy, so "
                  "random rollouts draw it (about 1 step in 5+k away from rocks) and now see "
                  "-100: this changes what the documented planner estimates; --rules native "
                  "plans with pomdp_py's own 0 and still scores the run with dbelief rewards"),
    dict(rule="sensor",
         pomdp_py="probability of a correct reading (1 + 2^(-d/20))/2 (its variable named eta is "
                  "already this probability), half_efficiency_dist=20, Euclidean d",
         handling="the same as dbelief; used unchanged"),
    dict(rule="Sample on a rock, rock becomes bad; exit East +10 and terminal; 0 reward "
              "after terminal; observation 'none' (None) for non-Check actions",
         pomdp_py="the same", handling="used unchanged"),
    dict(rule="episode end",
         pomdp_py="Environment never ends by itself; the example's test_planner stops when "
                  "the robot is in the exit column or after nsteps=100; simulations go on "
                  "past the terminal state with reward 0 until max_depth",
         handling="our loop stops at the exit (terminal) or after 200 steps; the in-search "
                  "behaviour past terminal is left (it adds 0 reward, costs only time)"),
    dict(rule="start belief",
         pomdp_py="example: 200 particles drawn from the uniform prior (init_particles_belief "
                  "hard-wires 200 whatever num_particles says), and particle reinvigoration "
                  "only copies existing particles (no transform), so with 2^k > 200 rock "
                  "configurations the true one is often missing from the belief for good",
         handling="default --init-belief exact: one particle per configuration (256 for k=8, "
                  "2048 for k=11), the uniform prior exactly; the reinvigoration floor is then "
                  "2^k; --init-belief 200 gives pomdp_py's example belief"),
    dict(rule="instance",
         pomdp_py="example draws a random instance (generate_instance); its main() calls an "
                  "undefined debug_instance() (NameError)",
         handling="built here with dbelief's rock cells (same rock ids) and start; true rock types "
                  "drawn good/bad with probability 1/2 each after random.seed(episode)"),
    dict(rule="action order",
         pomdp_py="actions listed from a Python set (order depends on the hash seed)",
         handling="fixed list North, East, South, West, Sample, Check_i; PYTHONHASHSEED=0; "
                  "matters only for ties"),
    dict(rule="particle deprivation",
         pomdp_py="POMCP.update raises ValueError when the real observation was never "
                  "simulated",
         handling="caught: pomdp_py's update_particles_belief on the previous root belief, "
                  "else the prior with sampled rocks bad; counted per episode"),
]


def machine_info(load_before, load_after, loads_during):
    try:
        model = [l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo")
                 if l.startswith("model name")][0]
    except Exception:
        model = platform.processor()
    return dict(cpu=model, cores=os.cpu_count(), python=platform.python_version(),
                platform=platform.platform(), process="single process, single thread",
                loadavg_before=load_before, loadavg_after=load_after,
                loadavg_1min_max_during=max(l[0] for l in loads_during) if loads_during else None,
                uptime_before=UPTIME_BEFORE,
                concurrent_work_note=(
                    "other work ran on this 2-core machine at the same time (1-min load "
                    "above 1.0 seen before/during/after), so seconds per decision are "
                    "upper-side figures" if max([load_before[0], load_after[0]]
                                                + [l[0] for l in loads_during]) > 1.0
                    else "no sizeable concurrent load seen (1-min load stayed at or below 1.0)"))


def uptime():
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except Exception:
        return None


UPTIME_BEFORE = None


def main():
    global UPTIME_BEFORE
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--instance", choices=sorted(INSTANCES), default="7_8")
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--max-episodes", type=int, default=0, help="0: no cap")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--init-belief", choices=["exact", "200"], default="exact")
    p.add_argument("--rules", choices=["spec", "native"], default="spec",
                   help="reward model the planner uses (the run is always scored with dbelief)")
    p.add_argument("--no-prune", dest="prune", action="store_false",
                   help="let POMCP consider moves off the grid (pomdp_py prunes them)")
    p.add_argument("--num-sims", type=int, default=POMCP_SETTINGS["num_sims"],
                   help="simulations per decision (pomdp_py's example: 10000; lower only "
                        "for smoke tests)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    inst = INSTANCES[args.instance]
    out = args.out or os.path.join(HERE, "pomdp_py_%s.json" % args.instance)

    UPTIME_BEFORE = uptime()
    load_before = list(os.getloadavg())
    loads = []
    budget = args.minutes * 60.0
    start = time.perf_counter()
    episodes = []
    seed = args.first_seed
    while True:
        elapsed = time.perf_counter() - start
        if episodes:
            mean_len = elapsed / len(episodes)
            if elapsed + mean_len > budget:
                break
        elif elapsed > budget:
            break
        if args.max_episodes and len(episodes) >= args.max_episodes:
            break
        ep = run_episode(seed, inst, args)
        episodes.append(ep)
        loads.append(list(os.getloadavg()))
        seed += 1
        print("episode %d: return %.2f, steps %d, %.3f s/decision, %s" % (
            ep["seed"], ep["discounted_return"], ep["steps"], ep["seconds_per_decision"],
            ep["actions"]), flush=True)
        write(out, args, inst, episodes, start, load_before, loads, final=False)
    write(out, args, inst, episodes, start, load_before, loads, final=True)
    print(json.dumps({k: v for k, v in json.load(open(out)).items()
                      if k not in ("episode_list", "rule_differences")}, indent=1))


def write(out, args, inst, episodes, start, load_before, loads, final):
    wall = time.perf_counter() - start
    rets = [e["discounted_return"] for e in episodes]
    m, se = mean_se(rets)
    mn, sen = mean_se([e["discounted_return_native_rules"] for e in episodes])
    total_decisions = sum(e["steps"] for e in episodes)
    res = dict(
        instance="RS(%s)" % args.instance.replace("_", ","),
        library="pomdp_py", pomdp_py_version=metadata.version("pomdp-py"),
        finished=final,
        settings=dict(planner="pomdp_py.POMCP", **dict(POMCP_SETTINGS, num_sims=args.num_sims),
                      budget_kind="number of simulations per decision (num_sims), "
                                  "not a planning time",
                      rollout_policy="agent policy model: uniform random over the listed "
                                     "actions (moves off the grid left out)" if args.prune
                      else "agent policy model: uniform random over all actions",
                      planner_reward_model="dbelief (pomdp_py's + the two -100 penalties)"
                      if args.rules == "spec" else "pomdp_py's own (no -100 penalties)",
                      init_belief="exact uniform prior, one particle per rock configuration"
                      if args.init_belief == "exact" else "200 particles from the uniform "
                      "prior (pomdp_py example)",
                      source="pomdp_py/problems/rocksample/rocksample_problem.py main()",
                      discount=GAMMA, max_steps=MAX_STEPS,
                      half_efficiency_dist=HALF_EFFICIENCY_DIST,
                      seeding="random.seed(i) for episode i, i = %d, %d, ...; PYTHONHASHSEED=0"
                      % (args.first_seed, args.first_seed + 1),
                      minutes_budget=args.minutes),
        episodes=len(episodes),
        mean_discounted_return=m, se_discounted_return=se,
        mean_discounted_return_scored_with_pomdp_py_rewards=mn,
        se_discounted_return_scored_with_pomdp_py_rewards=sen,
        mean_undiscounted_return=sum(e["undiscounted_return"] for e in episodes) / len(episodes),
        mean_steps=sum(e["steps"] for e in episodes) / len(episodes),
        mean_seconds_per_decision=sum(e["episode_seconds"] for e in episodes) / total_decisions,
        mean_seconds_per_decision_plan_only=sum(e["seconds_plan_only"] * e["steps"]
                                                for e in episodes) / total_decisions,
        mean_sims_per_decision=sum(e["sims_per_decision"] * e["steps"]
                                   for e in episodes) / total_decisions,
        episodes_exited=sum(e["exits"] for e in episodes),
        total_penalties_100=sum(e["penalties_100"] for e in episodes),
        total_deprivations=sum(e["deprivations"] for e in episodes),
        total_wall_seconds=wall,
        published=inst["published"],
        machine=machine_info(load_before, list(os.getloadavg()), loads),
        rule_differences=RULE_DIFFERENCES,
        episode_list=episodes,
    )
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(res, f, indent=1)
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
