"""Summarise a run from its two logs: the ground station's event log and its telemetry log.

The event log (JSON lines, gcs/events.py) says what the ground station decided and saw: the
plan it flew, each docking step and when it completed, how the mission ended. The .tlog
(MAVProxy's format, gcs/tlog.py) holds every MAVLink packet heard and sent; pymavlink reads
it like any other log. Which link each packet came in or went out on is in the sidecar
run.tlog.links, which gcs.tlog.read_tlog reads with it. Make both with a demo, then summarise:

    modquad-gcs demo t5 --events events.jsonl --tlog run.tlog
    python3 examples/read_run_logs.py events.jsonl run.tlog
"""

import argparse
from collections import Counter

from pymavlink import mavutil

from gcs.events import read_events
from gcs.tlog import read_tlog
from planner.plan import plan_from_dict


def summarise_events(path: str) -> None:
    log = read_events(path)  # skips (and counts) a torn last line or a corrupt one
    print(f"{path}: {len(log.events)} events, {log.partial_lines + log.bad_lines} unreadable")
    plan, docks = None, 0
    for event in log.events:
        kind = event["kind"]
        if kind == "mission_start":  # the plan as flown, in the plan file format
            plan = plan_from_dict(event["plan"], path)
            print(f"  shape {event['shape']}: {len(plan.modules)} modules, master {plan.master}")
        elif kind == "step_complete":
            number = event["plan_step"]  # 0 is the staging before the first dock
            print(f"  {f'step {number}' if number else 'staging'}: {event['seconds']:.1f} s")
            for step in plan.steps if plan is not None else ():
                if step.index == number and step.kind == "dock":
                    for dock in step.actions:
                        print(f"    docked {dock.docking} onto {dock.waiting}")
                        docks += 1
        elif kind == "failure":
            print(f"  failure: module {event['module']}, step {event['step']}: {event['reason']}")
        elif kind == "mission_end":
            outcome = "success" if event["success"] else "FAILED"
            print(f"  mission end: {outcome}: {event['message']}")
    print(f"  docks made: {docks}")
    kinds = Counter(event["kind"] for event in log.events)
    print("  events by kind: " + ", ".join(f"{k} {n}" for k, n in kinds.most_common()))


def summarise_tlog(path: str) -> None:
    tlog = mavutil.mavlink_connection(path)
    by_type: Counter[str] = Counter()
    by_sender: Counter[str] = Counter()  # MAVLink system.component
    stamps = []
    while (msg := tlog.recv_match()) is not None:
        if msg.get_type() == "BAD_DATA":
            continue
        by_type[msg.get_type()] += 1
        by_sender[f"{msg.get_srcSystem()}.{msg.get_srcComponent()}"] += 1
        stamps.append(msg._timestamp)  # the tlog record's time (Unix s)
    tlog.close()
    span = stamps[-1] - stamps[0] if stamps else 0.0
    print(f"{path}: {sum(by_type.values())} messages over {span:.1f} s")
    print("  by sender: " + ", ".join(f"{s} {n}" for s, n in sorted(by_sender.items())))
    print("  by type: " + ", ".join(f"{t} {n}" for t, n in by_type.most_common()))
    # The link is not in the tlog (two timestamp bits cannot name it): the sidecar has it.
    by_link: Counter[tuple[int | None, bool]] = Counter()
    for record in read_tlog(path):
        by_link[record.link, record.sent] += 1
    links = sorted({link for link, _ in by_link}, key=lambda link: (link is None, link))
    print(
        "  by link: "
        + ", ".join(f"{link} in {by_link[link, False]} out {by_link[link, True]}" for link in links)
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("events", help="the event log (modquad-gcs demo --events PATH)")
    parser.add_argument("tlog", help="the telemetry log (modquad-gcs demo --tlog PATH)")
    args = parser.parse_args()
    summarise_events(args.events)
    summarise_tlog(args.tlog)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
