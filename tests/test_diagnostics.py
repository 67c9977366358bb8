"""Step 6's diagnostics: the canonical scenes are what they say, and the statistics match hand computation."""
import numpy as np
import pytest
import torch

from platoon import diagnostics
from platoon.env import ACTIONS, FASTER, LANE_LEFT, SLOWER
from platoon.evaluation import greedy_policy, play
from platoon.madqn import QNetwork


def constant_q(bias) -> QNetwork:
    """A plain network whose Q-values are `bias` in every state."""
    net = QNetwork(noisy=False)
    with torch.no_grad():
        net.out.weight.zero_()
        net.out.bias.copy_(torch.tensor(bias, dtype=torch.float32))
    return net


def test_action_gap_by_hand():
    q = np.array([[1.0, 3.0, 2.0, 0.0, -1.0], [0.5, 0.5, 0.1, 0.2, 0.0]])
    assert diagnostics.action_gap(q).tolist() == [1.0, 0.0]


def test_canonical_scenes_are_what_they_say():
    """By hand: nearest first, the leader sees its follower 45 m behind (an AV: presence -1 with the default's AV
    flags; x: -1 + (-45 + 150) * 2 / 300 = -0.3),
    then the slow HDV 50 m ahead in its own lane (x: 1/3, y: 0, vx: -1 + (-5 + 80) * 2 / 160 = -0.0625), and the
    scripted platoon changes lane there; the lone follower keeps its lane; the follower whose predecessor moved to
    lane 0 follows it (LANE_LEFT)."""
    s = diagnostics.scenes()
    lead = s["leader behind a slow HDV, other lane free"]
    assert lead["agent"] == 0 and lead["obs"].shape == (4, 5, 5)
    np.testing.assert_allclose(lead["obs"][0, 1, :2], [-1.0, -0.3], atol=1e-6)
    np.testing.assert_allclose(lead["obs"][0, 2, :4], [1.0, 1 / 3, 0.0, -0.0625], atol=1e-6)
    assert lead["scripted"][0] == LANE_LEFT
    assert s["follower behind its predecessor, nothing else near"]["scripted"][1] not in (LANE_LEFT, 2)
    assert s["follower whose predecessor has just changed lane"]["scripted"][1] == LANE_LEFT


def test_q_in_scenes_and_agreement_by_hand():
    """Networks with the same Q-values everywhere: FASTER best by 0.5 (and SLOWER best by 0.2); every agent takes
    FASTER, no agents ever differ, and the other network disagrees on every agent-step."""
    faster = constant_q([0.0, 0.1, 0.0, 0.6, 0.0])
    slower = constant_q([0.0, 0.0, 0.0, 0.0, 0.2])
    rows = diagnostics.q_in_scenes({"f": faster})
    assert {r["greedy"] for r in rows} == {"FASTER"} and all(r["gap"] == pytest.approx(0.5) for r in rows)
    assert "| FASTER | 0.5000 | LANE_LEFT |" in diagnostics.format_scenes(rows)
    a = diagnostics.agreement(faster, slower, "low", [200], {"duration": 5})
    assert a["steps"] == 5 and a["agents_differ"] == 0.0 and a["differs_from"] == 1.0
    assert a["action_share"]["FASTER"] == 1.0 and a["median_gap"] == pytest.approx(0.5)
    assert diagnostics.agreement(slower, slower, "low", [200], {"duration": 5})["differs_from"] == 0.0
    assert ACTIONS[SLOWER] == "SLOWER" and ACTIONS[FASTER] == "FASTER"


def test_q_along_episode_follows_the_greedy_policy():
    """Oracle: play() of the same greedy policy on the same seed ends in the same place."""
    torch.manual_seed(0)
    net = QNetwork(noisy=True)
    trace = diagnostics.q_along_episode(net, "low", 201, {"duration": 12})
    (episode,) = play(greedy_policy(net), "low", [201], {"duration": 12})
    assert trace["q"].shape == (episode["steps"], 4, 5) and trace["actions"].shape == (episode["steps"], 4)
    assert (trace["actions"] == trace["q"].argmax(axis=2)).all()
    assert trace["info"]["overtakes"] == episode["overtakes"] and trace["info"]["crashed"] == episode["crashed"]


def test_diagnose_command_prints_both_networks_and_refuses_a_bad_checkpoint(tmp_path, capsys):
    """A tiny trained run: the scenes table has a row for the trained and the untrained network in each scene."""
    from platoon.__main__ import main
    from platoon.madqn import TrainConfig, train

    train(TrainConfig(episodes=1, warmup_steps=5, batch_size=8, eval_every=0, env_config={"duration": 4}),
          tmp_path / "run", progress=False)
    assert main(["diagnose", "--checkpoint", str(tmp_path / "run" / "checkpoint.pt"), "--seeds", "200"]) == 0
    out = capsys.readouterr().out
    for scene in diagnostics.SCENES:
        assert f"| {scene} | " in out and out.count(f"| {scene} | ") == 2
    assert "trained: 4 steps on env seeds 200-200" in out and "untrained: 4 steps" in out
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit):
        main(["diagnose", "--checkpoint", str(tmp_path / "bad.pt")])
    err = capsys.readouterr().err
    assert "not a platoon checkpoint" in err and len(err.strip().splitlines()) == 1
