"""Kill test (issue 6): SIGKILL a ``fogcal dry-run`` at random instants, resume, and check what survived.

    python bench/kill_resume.py [--trials N] [--seed S] [--procedure quick] [--imus N]

An uninterrupted reference dry-run is made first. Each trial starts the same dry-run and kills it at a
seeded random instant: a plan step drawn at random, 0 to 2 s (wall, drawn too) after the step starts, so
the instant does not depend on how busy the machine is. Then ``fogcal resume`` runs until the campaign
completes; a resume is itself killed at a random instant (a step not yet done) with probability
``--kill-resume`` (at most ``--max-kills`` kills per trial). A trial passes when the campaign completes
and:

- every point fitted before the first kill is bit-identical to the reference's (the run is
  deterministic until then);
- every point fitted before any later kill is unchanged in the final ``calibration.json``;
- every ``data/*.mcap`` opens with the indexed reader, no segment is recorded twice, and no partial
  file is left in ``data/``.

With ``--imus N`` every dry-run simulates N units: each unit's points and ``data/`` are checked so, in
its own directory (``units/<serial>/``).

Runs outside CI (a trial costs about two dry-runs).
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import Result, format_table
from orchestrator.campaign_dir import CampaignDir
from orchestrator.commands import load_procedure_text, read_text, resolve_procedure_path
from procedures.measure.plan import build_plan

RESUME_LIMIT = 10
TIMEOUT_S = 3600.0
# The kill lands this long (at most, uniformly) after the chosen step starts: inside most steps.
MAX_DELAY_S = 2.0
# Issue 15: a kill -9 during a dry-run of four units, then resume, completes every unit.
FOUR_UNITS = 4


def fogcal(*args: str | Path) -> list[str]:
    script = Path(sys.executable).with_name("fogcal")
    entry = [str(script)] if script.is_file() else [sys.executable, "-m", "orchestrator.cli"]
    return [*entry, *map(str, args)]


def unit_dirs(directory: Path) -> list[tuple[str, Path]]:
    """Each unit's campaign directory with its label: ``units/<serial>/`` of a several-unit campaign,
    or the campaign itself (label empty)."""
    units = CampaignDir(directory).units
    if not units.is_dir():
        return [("", directory)]
    return [(f"{p.name} ", p) for p in sorted(units.iterdir()) if p.is_dir()]


def points(directory: Path) -> dict[str, str]:
    """Every unit's calibration.json points as canonical JSON text, by unit and index (``SIM-0002 p1``)."""
    out: dict[str, str] = {}
    for label, unit in unit_dirs(directory):
        data = json.loads(CampaignDir(unit).calibration.read_text(encoding="utf-8"))
        out.update({f"{label}p{p['index']}": json.dumps(p, sort_keys=True) for p in data["points"]})
    return out


def journal_points(directory: Path) -> dict[str, str]:
    """The points every unit's journal holds now (as another process sees them), keyed as :func:`points`."""
    out: dict[str, str] = {}
    for label, unit in unit_dirs(directory):
        path = CampaignDir(unit).journal
        if not path.exists():
            continue
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            rows = db.execute("SELECT point, result FROM points WHERE superseded = 0").fetchall()
        except sqlite3.OperationalError:
            continue
        finally:
            db.close()
        out.update(
            {f"{label}p{index}": json.dumps(json.loads(result), sort_keys=True) for index, result in rows}
        )
    return out


def data_problems(directory: Path) -> list[str]:
    """What is wrong with each unit's ``data/``: files that do not open indexed, segments recorded twice,
    partials."""
    return [f"{label}{problem}" for label, unit in unit_dirs(directory) for problem in _data_problems(unit)]


def _data_problems(directory: Path) -> list[str]:
    problems: list[str] = []
    ids: Counter[str] = Counter()
    data = CampaignDir(directory).data
    for path in sorted(data.glob("*.mcap")):
        try:
            with path.open("rb") as stream:
                reader = make_reader(stream)
                summary = reader.get_summary()
                if summary is None or not summary.chunk_indexes:
                    problems.append(f"{path.name}: no summary or chunk index")
                    continue
                for _schema, _channel, message in reader.iter_messages(topics=["/campaign/segment"]):
                    ids[json.loads(message.data)["segment_id"]] += 1
        except Exception as exc:
            problems.append(f"{path.name}: {type(exc).__name__}: {exc}")
    problems += [f"segment {segment} recorded {n} times" for segment, n in ids.items() if n > 1]
    problems += [f"partial file left in data/: {p.name}" for p in data.glob("*.part")]
    return problems


@dataclass
class Trial:
    index: int
    kills: list[str] = field(default_factory=list)
    points_at_kills: list[dict[str, str]] = field(default_factory=list)
    exit_codes: list[int] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.problems


@dataclass(frozen=True)
class KillAt:
    """Kill once ``step_id`` has started (or already finished) and ``delay_s`` wall seconds more have
    passed: a random instant that does not depend on how busy the machine is."""

    step_id: str
    delay_s: float

    def describe(self) -> str:
        return f"{self.step_id}+{self.delay_s:.2f}s"


def step_started(directory: Path, step_id: str) -> bool:
    path = CampaignDir(directory).journal
    if not path.exists():
        return False
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        row = db.execute(
            "SELECT 1 FROM steps WHERE step_id = ? AND state IN ('running', 'done')", (step_id,)
        ).fetchone()
    except sqlite3.OperationalError:
        return False
    finally:
        db.close()
    return row is not None


def run_until(argv: list[str], directory: Path, kill: KillAt | None) -> int | None:
    """Run ``argv``; SIGKILL it at ``kill``. Returns its exit code, or None if it was killed."""
    process = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + TIMEOUT_S
    kill_at: float | None = None
    while process.poll() is None:
        now = time.monotonic()
        if kill is not None and kill_at is None and step_started(directory, kill.step_id):
            kill_at = now + kill.delay_s
        if (kill_at is not None and now >= kill_at) or now > deadline:
            process.send_signal(signal.SIGKILL)
            process.wait()
            return None
        time.sleep(0.005)
    return process.returncode


@dataclass(frozen=True)
class Reference:
    """The uninterrupted run's points: as the journal holds them and as calibration.json has them."""

    journal: dict[str, str]
    calibration: dict[str, str]


def pending_steps(directory: Path, plan_ids: list[str]) -> list[str]:
    path = CampaignDir(directory).journal
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        done = {row[0] for row in db.execute("SELECT step_id FROM steps WHERE state = 'done'")}
    finally:
        db.close()
    return [step_id for step_id in plan_ids if step_id not in done]


def run_trial(
    index: int,
    out: Path,
    procedure: str,
    plan_ids: list[str],
    reference: Reference,
    rng: random.Random,
    p_kill: float,
    max_kills: int,
    imus: int = 1,
) -> Trial:
    trial = Trial(index)
    kill = KillAt(rng.choice(plan_ids), rng.uniform(0.0, MAX_DELAY_S))
    code = run_until(
        fogcal("dry-run", "--procedure", procedure, "--imus", str(imus), "--out", out), out, kill
    )
    if code is not None:
        # Finished before the kill (the last steps are short): an uninterrupted run, checked as one.
        trial.exit_codes.append(code)
        if code not in (0, 4):
            trial.problems.append(f"the dry-run exited {code}")
        elif points(out) != reference.calibration:
            trial.problems.append("an uninterrupted run differs from the reference")
        trial.problems += data_problems(out)
        return trial
    trial.kills.append(kill.describe())
    trial.points_at_kills.append(journal_points(out))
    for _ in range(RESUME_LIMIT):
        pending = pending_steps(out, plan_ids)
        kill_resume = len(trial.kills) < max_kills and rng.random() < p_kill
        again = (
            KillAt(rng.choice(pending), rng.uniform(0.0, MAX_DELAY_S)) if kill_resume and pending else None
        )
        code = run_until(fogcal("resume", out), out, again)
        if code is None:
            assert again is not None
            trial.kills.append(again.describe())
            trial.points_at_kills.append(journal_points(out))
            continue
        trial.exit_codes.append(code)
        if code in (0, 4):
            break
        if code != 3:
            trial.problems.append(f"fogcal resume exited {code}")
            return trial
    else:
        trial.problems.append(f"not complete after {RESUME_LIMIT} resumes")
        return trial
    final = points(out)
    final_journal = journal_points(out)
    if sorted(final) != sorted(reference.calibration):
        trial.problems.append(f"points {sorted(final)}, reference has {sorted(reference.calibration)}")
    for number, before in enumerate(trial.points_at_kills):
        for point, text in before.items():
            if number == 0 and (
                text != reference.journal.get(point) or final.get(point) != reference.calibration.get(point)
            ):
                trial.problems.append(
                    f"point {point}, fitted before the first kill, differs from the reference"
                )
            if final_journal.get(point) != text:
                trial.problems.append(f"point {point}, fitted before kill {number + 1}, changed")
    trial.problems += data_problems(out)
    return trial


def kill_resume(
    trials: int, seed: int, procedure: str, p_kill: float, max_kills: int, keep: Path | None, imus: int = 1
) -> list[Trial]:
    base = Path(tempfile.mkdtemp(prefix="fogcal-kill-resume-")) if keep is None else keep
    base.mkdir(parents=True, exist_ok=True)
    try:
        path = resolve_procedure_path(procedure)
        reference_dir = base / "reference"
        start = time.monotonic()
        done = subprocess.run(
            fogcal("dry-run", "--procedure", procedure, "--imus", str(imus), "--out", reference_dir),
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
            check=False,
        )
        wall_s = time.monotonic() - start
        if done.returncode not in (0, 4):
            raise SystemExit(f"reference dry-run failed (exit {done.returncode}): {done.stderr.strip()}")
        reference = Reference(journal_points(reference_dir), points(reference_dir))
        print(
            f"reference dry-run of {procedure}, {imus} unit(s): {wall_s:.1f} s wall, "
            f"{len(reference.calibration)} points",
            flush=True,
        )
        plan_ids = [step.id for step in build_plan(load_procedure_text(read_text(path), str(path)))]
        rng = random.Random(seed)
        results: list[Trial] = []
        for index in range(trials):
            trial = run_trial(
                index,
                base / f"trial-{index:03d}",
                procedure,
                plan_ids,
                reference,
                rng,
                p_kill,
                max_kills,
                imus,
            )
            results.append(trial)
            verdict = "ok" if trial.passed else "FAILED: " + "; ".join(trial.problems)
            kills = ", ".join(trial.kills) or "never (it finished first)"
            fitted = [sorted(p) for p in trial.points_at_kills]
            print(
                f"trial {index}: killed at {kills} (points fitted by then: {fitted}), "
                f"resume exits {trial.exit_codes}: {verdict}",
                flush=True,
            )
        return results
    finally:
        if keep is None:
            shutil.rmtree(base, ignore_errors=True)


def run(quick: bool) -> list[Result]:
    """Benchmark-suite entry point: 3 trials of quick.yaml (``quick``) or 20, then of four units 2 or 5."""
    figures = []
    for imus, trials in ((1, 3 if quick else 20), (FOUR_UNITS, 2 if quick else 5)):
        results = kill_resume(trials, 1, "quick", 0.3, 3, None, imus)
        intact = sum(t.passed for t in results)
        name = f"kill -9 and resume, {imus} unit(s): campaigns intact of {trials}"
        figures.append(Result.against(name, intact, "", f">= {trials}"))
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--trials", type=int, default=5, help="number of killed campaigns (default 5)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the kill instants (default 1)")
    parser.add_argument("--procedure", default="quick", help="procedure name or file (default quick)")
    parser.add_argument(
        "--kill-resume", type=float, default=0.3, help="probability that a resume is killed too (default 0.3)"
    )
    parser.add_argument("--max-kills", type=int, default=3, help="most kills per trial (default 3)")
    parser.add_argument("--keep", type=Path, help="keep the campaign directories here")
    parser.add_argument("--imus", type=int, default=1, help="units of each dry-run (default 1)")
    args = parser.parse_args(argv)
    if args.trials < 1 or not 0.0 <= args.kill_resume <= 1.0 or args.max_kills < 1:
        parser.error("--trials >= 1, 0 <= --kill-resume <= 1, --max-kills >= 1")
    results = kill_resume(
        args.trials, args.seed, args.procedure, args.kill_resume, args.max_kills, args.keep, args.imus
    )
    intact = sum(t.passed for t in results)
    print(f"campaigns completed with every earlier point intact: {intact} of {len(results)}")
    print(
        format_table([Result.against("campaigns intact", intact, f"of {len(results)}", f">= {len(results)}")])
    )
    return 0 if intact == len(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
