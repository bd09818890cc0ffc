"""Do the state critic's sub-goals agree with the tasks' own success checks?

    python -m ops.bench.subgoal_agreement [--episodes 3] [--suites robosuite,libero_object] [--tasks T1,T2]

For every registered task with a scripted expert, the expert runs from initial states 0..N-1
(LIBERO's fixed states; seeds for robosuite). The state progress critic (the stand-in for VLAC)
scores the rule decomposition of the task's instruction at every step, and a ``ProgressMonitor``
scores it as the rollout engine does (every 16 steps, the environment's success passed in). With
s the step at which the environment first reports success (the episode ends there), and the
achievement threshold of ``RewardConfig`` (0.9), each sub-goal is judged by:

* **scorer**: its progress reaches the threshold at some step <= s, from the scorer alone (no
  credit from the success). A *final* sub-goal, the last one on its object whose result is a
  state that must still hold when the task is done (lift, place, push, open, close, turn on/off),
  must be at the threshold at s itself: that is where its scorer has to agree with the task's
  predicate.
* **ARS**: ``agentic_vla.rl.rewards.subgoal_achieved`` on the monitor's trace (milestones every 64 steps and
  the last check), which is what the capability estimates c_k count, success credit included;
  ``ARS, no credit`` is the same rule on the scorer's values at the monitor's check steps.
* **premature**: the scorer first reaches the threshold more than one check interval (16 steps,
  ``PREMATURE_MARGIN``) before the sub-goal's physical event; an event that never happens in the
  episode counts as coming after its last step. Within one interval, ARS, which reads the critic
  every 16 steps, cannot tell the two apart. Events are read from privileged state, independently of the scorers:

  - reach: the grip site enters one of the object's collision boxes (a drawer: the drawer body
    its joint moves), or the gripper touches the object, dated back to when the gripper began
    closing if it has been closing since (a rim grasp, LIBERO's bowls, sits just outside the box
    and touches only when the fingers meet the rim, ~9 steps after they start to close);
  - grasp: robosuite's grasp check holds;
  - lift: the object is grasped and touches nothing but the robot;
  - place, push: the object is let go after a grasp (neither grasped nor touched by the
    gripper), or the task's own check for it holds (LIBERO: the goal predicate that names it;
    robosuite: the task's success);
  - open, close, turn on, turn off: LIBERO's own predicate on the fixture holds (robosuite's
    Door: the task's success).

A sub-goal *agrees* in an episode when the scorer achieves it (as above) and not prematurely.
Writes ``results/subgoal_agreement/subgoal_agreement.json`` and a Markdown table per task.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agentic_vla.critics import CriticContext, ProgressMonitor, ProgressTrace, StateProgressCritic
from agentic_vla.decomposers import RuleBasedDecomposer
from agentic_vla.rl.rewards import RewardConfig, subgoal_achieved
from agentic_vla.subgoals import SubGoal
from ops.bench.common import BenchmarkRecord, select_expert_tasks

SUITES = ("robosuite", "libero_spatial", "libero_object", "libero_goal", "libero_10")
PREMATURE_MARGIN = 16  # env steps: one progress-check interval (paper, Table 8)
STATE_SKILLS = ("lift", "place", "push", "open", "close", "turn_on", "turn_off")
_LIBERO_PREDICATE = {"open": "open", "close": "close", "turn_on": "turnon", "turn_off": "turnoff"}


@dataclass
class SubgoalOutcome:
    text: str
    skill: str
    scorer: str  # the critic's grounding: a skill, or "task_success"
    final: bool  # must still hold when the task succeeds
    achieved_step: int | None = None  # first step with scorer progress >= threshold
    event_step: int | None = None  # first step of the physical event
    at_success: float | None = None  # scorer progress at the success step
    scorer_achieved: bool = False  # by the success step (at it, for a final sub-goal)
    ars_achieved: bool = False  # subgoal_achieved on the monitor's trace (success credit included)
    ars_achieved_no_credit: bool = False
    premature: bool = False

    @property
    def agrees(self) -> bool:
        return self.scorer_achieved and not self.premature


@dataclass
class EpisodeOutcome:
    init_state: int
    success: bool
    steps: int
    success_step: int | None
    subgoals: list[SubgoalOutcome] = field(default_factory=list)


class _Events:
    """The physical events of one episode's sub-goals, from privileged state at every step."""

    def __init__(self, env, critic: StateProgressCritic, subgoals: list[SubGoal]) -> None:
        self.env = env
        self.resolutions = critic.resolve(env, subgoals)
        model = env.raw.sim.model
        robot = env.raw.robots[0]
        self._robot_bodies = _subtree(model, {model.body_name2id(robot.robot_model.root_body)})
        self._gripper = set(_geoms(model, _subtree(model, {model.body_name2id(robot.gripper.root_body)})))
        sites = getattr(env.raw, "object_sites_dict", {})
        self._bodies = []  # per sub-goal: the bodies that make up its object, or None for a point
        for r in self.resolutions:
            roots = None
            if r.object is not None and r.object in sites:  # a region: the drawer its joints move
                joints = getattr(sites[r.object], "joints", None) or ()
                roots = {int(model.jnt_bodyid[model.joint_name2id(j)]) for j in joints} or None
            elif r.object is not None:
                try:
                    roots = {model.body_name2id(env.privileged.object_model(r.object).root_body)}
                except KeyError:  # a fixed point (robosuite's bin compartments)
                    roots = None
            self._bodies.append(None if roots is None else _subtree(model, roots))
        self._was_grasped = [False] * len(subgoals)
        self._closing_since: int | None = None  # the step the gripper command last turned to close
        self.first: list[int | None] = [None] * len(subgoals)
        self._goal = env.privileged.goal_predicates()

    def _contacts(self, bodies: np.ndarray) -> tuple[bool, bool]:
        """(touched by the gripper, touching anything that is not the robot)."""
        model, data = self.env.raw.sim.model, self.env.raw.sim.data
        gripper = other = False
        for i in range(data.ncon):
            g1, g2 = int(data.contact[i].geom1), int(data.contact[i].geom2)
            for mine, theirs in ((g1, g2), (g2, g1)):
                if bodies[model.geom_bodyid[mine]] and not bodies[model.geom_bodyid[theirs]]:
                    gripper = gripper or theirs in self._gripper
                    other = other or not self._robot_bodies[model.geom_bodyid[theirs]]
        return gripper, other

    def _inside(self, bodies: np.ndarray) -> bool:
        """The gripper site lies inside one of the object's collision boxes."""
        model, data = self.env.raw.sim.model, self.env.raw.sim.data
        geoms = _geoms(model, bodies)
        rot = np.asarray(data.geom_xmat[geoms]).reshape(-1, 3, 3)
        centre = np.asarray(data.geom_xpos[geoms]) + np.einsum("nij,nj->ni", rot, model.geom_aabb[geoms, :3])
        local = np.einsum("nji,nj->ni", rot, self.env.privileged.eef_pos() - centre)
        return bool(np.any(np.all(np.abs(local) <= model.geom_aabb[geoms, 3:], axis=1)))

    def _placed(self, r) -> bool:
        """The task's own check for this object's placement (robosuite tasks have one goal)."""
        named = [p for p in self._goal if len(p) > 2 and p[1] == r.object]
        if named:
            return any(self.env.privileged.eval_predicate(p) for p in named)
        return self.env.check_success()

    def update(self, step: int, gripper_command: float = -1.0) -> None:
        """Events at ``step``; ``gripper_command`` is the action's last entry (+1 closes)."""
        if gripper_command <= 0:
            self._closing_since = None
        elif self._closing_since is None:
            self._closing_since = step
        priv = self.env.privileged
        for k, r in enumerate(self.resolutions):
            if self.first[k] is not None or r.object is None:
                continue
            skill, bodies = r.subgoal.skill, self._bodies[k]
            touched, supported = self._contacts(bodies) if bodies is not None else (False, True)
            if skill == "reach":
                if touched and self._closing_since is not None:
                    self.first[k] = self._closing_since
                elif touched or (bodies is not None and self._inside(bodies)):
                    self.first[k] = step
                continue
            elif skill in ("grasp", "lift", "place", "push"):
                grasped = bodies is not None and priv.is_grasped(r.object)
                if skill == "grasp":
                    happened = grasped
                elif skill == "lift":
                    happened = grasped and not supported
                else:
                    let_go = self._was_grasped[k] and not grasped and not touched
                    happened = let_go or self._placed(r)
                self._was_grasped[k] = self._was_grasped[k] or grasped
            elif self._goal:
                happened = priv.eval_predicate([_LIBERO_PREDICATE[skill], r.object])
            else:
                happened = self.env.check_success()
            if happened:
                self.first[k] = step


def _subtree(model, roots: set[int]) -> np.ndarray:
    inside = np.zeros(model.nbody, dtype=bool)
    for body in range(model.nbody):  # parents precede children in MuJoCo's body order
        inside[body] = body in roots or (body > 0 and inside[model.body_parentid[body]])
    return inside


def _geoms(model, bodies: np.ndarray) -> np.ndarray:
    return np.array([g for g in range(model.ngeom) if bodies[model.geom_bodyid[g]]
                     and (model.geom_contype[g] or model.geom_conaffinity[g])], dtype=int)


def _final_flags(subgoals: list[SubGoal]) -> list[bool]:
    """The last sub-goal on each object, when its result is a state the finished task keeps."""
    last: dict[str, int] = {}
    for k, s in enumerate(subgoals):
        last[s.object] = k
    return [k == last[s.object] and s.skill in STATE_SKILLS for k, s in enumerate(subgoals)]


def run_episode(env, expert, critic: StateProgressCritic, subgoals: list[SubGoal], init_state: int,
                reward: RewardConfig | None = None) -> EpisodeOutcome:
    """One expert episode scored densely and by a ProgressMonitor; see the module docstring."""
    reward = reward or RewardConfig()
    threshold = reward.success_threshold
    obs, _ = env.reset(init_state_index=init_state)
    expert.reset(env, obs)
    monitor = ProgressMonitor(critic, subgoals, reward.check_interval)
    monitor.start(CriticContext.from_env(env, obs, 0))
    events = _Events(env, critic, subgoals)
    events.update(0)
    dense = [critic.progress(CriticContext.from_env(env, obs, 0), subgoals)]
    step, success = 0, False
    while True:
        action = np.clip(np.asarray(expert.act(env, obs), dtype=np.float32), -1.0, 1.0)
        obs, _r, terminated, truncated, info = env.step(action)
        step += 1
        context = CriticContext.from_env(env, obs, step)
        dense.append(critic.progress(context, subgoals))
        events.update(step, float(action[6]))
        monitor.after_step(context, success=bool(info["success"]))
        if terminated or truncated:
            success = bool(terminated)
            break
    trace = monitor.finish(CriticContext.from_env(env, obs, step))
    dense = np.stack(dense)
    end = step  # the episode stops on its first successful step
    check_steps = [t for t in range(0, end + 1, reward.check_interval)] + ([end] if end % reward.check_interval else [])
    raw = ProgressTrace(tuple(subgoals), critic.name)
    for t in check_steps:
        raw.record(t, dense[t])
    ars = subgoal_achieved(trace, reward)
    ars_raw = subgoal_achieved(raw, reward)
    outcome = EpisodeOutcome(init_state, success, step, end if success else None)
    finals = _final_flags(subgoals)
    for k, (s, r) in enumerate(zip(subgoals, events.resolutions)):
        hits = np.flatnonzero(dense[:, k] >= threshold)
        achieved_step = int(hits[0]) if len(hits) else None
        event = events.first[k]
        o = SubgoalOutcome(s.text, s.skill, r.scorer, finals[k], achieved_step, event,
                           ars_achieved=bool(ars[k]), ars_achieved_no_credit=bool(ars_raw[k]))
        if success:
            o.at_success = round(float(dense[end, k]), 3)
            o.scorer_achieved = bool(dense[end, k] >= threshold) if o.final else achieved_step is not None
        # An event the episode's end cut off could only have come after it.
        due = step if event is None else event
        o.premature = achieved_step is not None and achieved_step < due - PREMATURE_MARGIN
        outcome.subgoals.append(o)
    return outcome


def measure(spec, episodes: int, use_text_encoder: bool = True) -> dict:
    from agentic_vla.envs import make_env
    from agentic_vla.experts import expert_for

    subgoals = RuleBasedDecomposer().decompose(spec.instruction)
    critic = StateProgressCritic(use_text_encoder=use_text_encoder)
    env = make_env(spec)
    start = time.perf_counter()
    try:
        outcomes = [run_episode(env, expert_for(spec), critic, subgoals, i) for i in range(episodes)]
        grounding = critic.describe(env, subgoals)
    finally:
        env.close()
    return summarise(spec, subgoals, outcomes, grounding, time.perf_counter() - start)


def summarise(spec, subgoals: list[SubGoal], outcomes: list[EpisodeOutcome], grounding: list[dict],
              wall_s: float) -> dict:
    won = [o for o in outcomes if o.success]
    rows = []
    for k, s in enumerate(subgoals):
        mine = [o.subgoals[k] for o in outcomes]
        at_success = [o.subgoals[k] for o in won]
        rows.append({
            "subgoal": s.text, "skill": s.skill, "scorer": mine[0].scorer, "final": mine[0].final,
            "scorer_achieved": sum(x.scorer_achieved for x in at_success),
            "ars_achieved": sum(x.ars_achieved for x in at_success),
            "ars_achieved_no_credit": sum(x.ars_achieved_no_credit for x in at_success),
            "premature": sum(x.premature for x in mine),
            "agrees": sum(x.agrees for x in at_success),
            "mean_at_success": round(float(np.mean([x.at_success for x in at_success])), 3) if at_success else None,
        })
    return {
        "instruction": spec.instruction,
        "episodes": len(outcomes),
        "successes": len(won),
        "subgoals": rows,
        "grounding": grounding,
        "episodes_detail": [{
            "init_state": o.init_state, "success": o.success, "steps": o.steps, "success_step": o.success_step,
            "subgoals": [{"subgoal": x.text, "achieved_step": x.achieved_step, "event_step": x.event_step,
                          "at_success": x.at_success, "scorer_achieved": x.scorer_achieved,
                          "ars_achieved": x.ars_achieved, "ars_achieved_no_credit": x.ars_achieved_no_credit,
                          "premature": x.premature} for x in o.subgoals],
        } for o in outcomes],
        "wall_time_s": round(wall_s, 1),
    }


def totals(results: dict) -> dict:
    cells = [(r, row) for r in results.values() for row in r["subgoals"]]
    judged = sum(r["successes"] for r, _ in cells)
    return {
        "tasks": len(results),
        "episodes": sum(r["episodes"] for r in results.values()),
        "successes": sum(r["successes"] for r in results.values()),
        "subgoal_judgements": judged,  # (successful episode, sub-goal) pairs
        "agrees": sum(row["agrees"] for _, row in cells),
        "scorer_achieved": sum(row["scorer_achieved"] for _, row in cells),
        "ars_achieved": sum(row["ars_achieved"] for _, row in cells),
        "ars_achieved_no_credit": sum(row["ars_achieved_no_credit"] for _, row in cells),
        "premature": sum(row["premature"] for _, row in cells),
        "premature_of": sum(r["episodes"] for r, _ in cells),
    }


def _baseline_lines(results: dict, baseline: dict) -> list[str]:
    """Before/after, per task: sub-goal judgements that agree and premature achievements."""
    then = baseline["results"]
    t0, t1 = then["totals"], totals(results)
    lines = ["## Against a baseline run", "",
             f"Baseline: `{baseline['command']}` ({baseline['started_utc']}; {baseline['notes']}).", "",
             f"Agree: {t0['agrees']}/{t0['subgoal_judgements']} before, {t1['agrees']}/{t1['subgoal_judgements']} now; "
             f"ARS achieved at success: {t0['ars_achieved']} before, {t1['ars_achieved']} now; premature: "
             f"{t0['premature']}/{t0['premature_of']} before, {t1['premature']}/{t1['premature_of']} now.", "",
             "| task | agree before | agree now | premature before | premature now |", "|---|---|---|---|---|"]
    for name, r in results.items():
        old = then["tasks"].get(name)
        if old is None:
            continue
        cells = [(sum(row["agrees"] for row in x["subgoals"]), x["successes"] * len(x["subgoals"]),
                  sum(row["premature"] for row in x["subgoals"]), x["episodes"] * len(x["subgoals"])) for x in (old, r)]
        lines.append(f"| {name} | {cells[0][0]}/{cells[0][1]} | {cells[1][0]}/{cells[1][1]} | "
                     f"{cells[0][2]}/{cells[0][3]} | {cells[1][2]}/{cells[1][3]} |")
    return lines + [""]


def markdown(results: dict, without: list[str], episodes: int, baseline: dict | None = None) -> str:
    t = totals(results)
    lines = [
        f"# Sub-goal achievement against the task's own success ({episodes} expert episodes per task)", "",
        "At the step the environment first reports success: how many successful episodes had each sub-goal "
        "achieved (progress >= 0.9) by the state critic's scorer alone (a final sub-goal at that very step), "
        "by ARS's rule on the monitor's trace with and without the success credit; and in how many of all "
        f"episodes the scorer achieved it more than {PREMATURE_MARGIN} steps before its physical event "
        "(see `ops/bench/subgoal_agreement.py`).", "",
        f"Overall: {t['agrees']}/{t['subgoal_judgements']} sub-goal judgements agree (scorer alone, not premature); "
        f"scorer {t['scorer_achieved']}, ARS {t['ars_achieved']} (no credit: {t['ars_achieved_no_credit']}); "
        f"premature {t['premature']}/{t['premature_of']}; expert success {t['successes']}/{t['episodes']} "
        f"over {t['tasks']} tasks.", "",
        "Definitions. *Scorer achieved*: progress >= 0.9 at some step up to the success step, from the scorer "
        "alone; a *final* sub-goal (the last on its object whose result the finished task keeps: lift, place, "
        "push, open, close, turn on/off) at the success step itself. *ARS achieved*: `subgoal_achieved` on the "
        "ProgressMonitor's trace (checks every 16 steps, milestones every 64 and the last check), with the "
        "success credit; *no credit*: the same rule on the scorer's own values. *Premature*: the scorer first "
        f"reaches 0.9 more than {PREMATURE_MARGIN} steps (one check interval) before the sub-goal's physical "
        "event (one that never happens counts as after the episode's last step). Events: reach, the grip "
        "site enters the object's collision boxes or the gripper touches it (dated back to when it began "
        "closing, if it has been closing since); grasp, robosuite's grasp check; lift, grasped and "
        "touching nothing but the robot; place/push, let go after a grasp or the task's own check for it "
        "(BDDL predicate, robosuite success); open/close/turn on/off, LIBERO's predicate (robosuite Door: "
        "success).", "",
    ]
    if baseline is not None:
        lines += _baseline_lines(results, baseline)
    for name, r in results.items():
        n = r["successes"]
        lines += [f"## {name}: \"{r['instruction']}\"", "",
                  f"Expert episodes {r['episodes']}, task success {n}/{r['episodes']}.", "",
                  "| sub-goal | scorer | final | scorer achieved | ARS achieved | ARS, no credit | "
                  "progress at success | premature |",
                  "|---|---|---|---|---|---|---|---|"]
        for row in r["subgoals"]:
            lines.append(f"| {row['subgoal']} | {row['scorer']} | {'yes' if row['final'] else ''} | "
                         f"{row['scorer_achieved']}/{n} | {row['ars_achieved']}/{n} | "
                         f"{row['ars_achieved_no_credit']}/{n} | {row['mean_at_success']} | "
                         f"{row['premature']}/{r['episodes']} |")
        lines.append("")
    lines.append("Tasks without an expert: " + (", ".join(without) if without else "none") + ".")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=3, help="initial states per task (0..N-1)")
    parser.add_argument("--suites", default=",".join(SUITES), help=f"comma-separated, from {', '.join(SUITES)}")
    parser.add_argument("--tasks", default="", help="comma-separated task names (overrides --suites)")
    parser.add_argument("--out", default="results/subgoal_agreement/subgoal_agreement.json")
    parser.add_argument("--baseline", default="", help="an earlier run's JSON to compare with, per task")
    parser.add_argument("--notes", default="", help="appended to the record's notes (e.g. which scorers ran)")
    args = parser.parse_args()

    specs, with_expert, without = select_expert_tasks(args.suites, args.tasks)
    record = BenchmarkRecord("subgoal_agreement",
                             notes="state critic (default options) on the rule decomposition of each task's "
                                   "instruction; scripted experts, lowdim, one process"
                                   + (f"; {args.notes}" if args.notes else ""))
    reward = RewardConfig()
    record.settings = {"episodes_per_task": args.episodes, "init_states": f"0..{args.episodes - 1}",
                       "tasks": [s.name for s in specs], "threshold": reward.success_threshold,
                       "check_interval": reward.check_interval, "milestone_interval": reward.milestone_interval,
                       "premature_margin_steps": PREMATURE_MARGIN, "decomposer": "rule", "critic": "state"}
    for spec in with_expert:
        record.results[spec.name] = r = measure(spec, args.episodes)
        bad = [row["subgoal"] for row in r["subgoals"] if row["agrees"] < r["successes"] or row["premature"]]
        print(f"{spec.name}: success {r['successes']}/{r['episodes']}, disagreeing: {bad or '-'} "
              f"({r['wall_time_s']} s)", flush=True)
    record.settings["tasks_without_expert"] = without
    record.results = {"totals": totals(record.results), "tasks": record.results}
    baseline = json.loads(Path(args.baseline).read_text()) if args.baseline else None
    record.write(args.out, markdown=markdown(record.results["tasks"], without, args.episodes, baseline))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
