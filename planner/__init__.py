"""ModQuad-Vi planner: target shapes, assembly/reconfiguration planning, plan files. No networking."""
