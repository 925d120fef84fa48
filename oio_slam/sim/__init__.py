"""The simulated world: plume models, sensor models, the simulated arm, scenarios."""
