"""Test support, one place for what the tests (and benchmarks) share.

- `ports`: free UDP/TCP ports on 127.0.0.1;
- `processes`: waiting for a child's ready line, stopping a child;
- `sitl`: `modquad-sitl` on free ports (`running_sitl`, `start_sitl`);
- `ground_station`: a minimal MAVLink ground station for the simulator's vehicles;
- `agents`: the agent exchange's test ground station (`AgentHarness`) and an agent without a
  vehicle;
- `cli`: `modquad-gcs` as its own process or in this one;
- `plans`: the planner tests' checks (`assert_valid`, `structure_of`, `random_starts`);
- `demo`: the whole demo run in a test's directory (`run_test_demo`);
- `waiting`: waiting for a condition with a timeout (`wait_until`, `wait_for`);
- `fault_proxy`, `mavlink_fuzz`, `docked_sitl`: a lossy-link proxy, a MAVLink fuzzer and a
  simulator started docked (tools, each also runnable with `python3 -m tests.support.NAME`
  where it has a command line).
"""
