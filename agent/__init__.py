"""The agents that are not the robot: `agent.vision` (the vision agent) and `agent.cell` (the cell
tooling: CLI, simulation, benches, deploy configs)."""
