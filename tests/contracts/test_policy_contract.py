"""The Policy contract against every algo of config.ALGOS, built through make_policy.

rl runs on a small Expected SARSA table trained here (20 episodes of 20 steps on one world,
well under a second) and saved, so make_policy loads it as ``--rl-model`` would: the contract
is about the interface, not how well the table was trained.
"""

from __future__ import annotations

import pytest

from contracts.policy_contract import PolicyContract
from oio_slam.app.pipeline import ESTIMATOR_POLICIES, load_calibration, make_policy, workspace_for
from oio_slam.config import ALGOS, TrialSpec

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="session")
def rl_table(tmp_path_factory, arm_model):
    from oio_slam.app.train import scenario_plume_factory
    from oio_slam.control.rl import QTable
    from oio_slam.control.train import save_q_table, train_policy
    from oio_slam.sim.scenario import default_scenario

    policy = train_policy(
        plume_factory=scenario_plume_factory(default_scenario("mox")),
        n_worlds=1,
        episodes=20,
        steps=20,
        workspace=workspace_for(arm_model),
    )
    table = QTable(algo="expected_sarsa", q=policy.q, grid=policy.grid)
    return save_q_table(tmp_path_factory.mktemp("rl") / "table.npz", table)


@pytest.mark.parametrize("algo", ALGOS)
class TestEveryPolicy(PolicyContract):
    @pytest.fixture
    def range_model(self):
        return load_calibration("mox")

    @pytest.fixture
    def policy(self, algo, arm_model, range_model, request):
        self.uses_bank = algo in ESTIMATOR_POLICIES
        rl_model = str(request.getfixturevalue("rl_table")) if algo == "rl" else None
        spec = TrialSpec(algo=algo, rl_model=rl_model)
        return make_policy(spec, arm_model, range_model)
