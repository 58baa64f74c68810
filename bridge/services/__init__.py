"""The long-running services on Zenoh (planner, MPC, plant) and the supervisor of a deployment (processes)."""
