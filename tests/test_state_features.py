"""State-vector inputs: a value on positions only, and a pessimistic value start."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vision_mscp.agents import online as online_module
from vision_mscp.agents.mscp import MSCPAgent
from vision_mscp.agents.presets import method_spec
from vision_mscp.config import AgentConfig, NetworkConfig, config_from_dict
from vision_mscp.errors import UserError
from vision_mscp.nets.encoders import MLPEncoder, StateFeatures

D = 4  # x, y, vx, vy


def small_net(**kw) -> NetworkConfig:
    return NetworkConfig(**{"goal_rep_mlp_dims": (16,), "value_hidden_dims": (16,), "scp_hidden_dims": (16,),
                            "policy_hidden_dims": (16,), **kw})


def test_state_features_keep_each_inputs_first_entries():
    f = StateFeatures(D, num_inputs=2, keep_dims=2)
    x = torch.arange(16.0).reshape(2, 8)  # rows [g ; s], each 4 wide
    np.testing.assert_array_equal(f(x).numpy(), [[0, 1, 4, 5], [8, 9, 12, 13]])
    assert f.out_dim == 4


def test_plain_features_are_the_identity():
    f = StateFeatures(D, num_inputs=2)
    x = torch.randn(3, 2 * D)
    assert f(x) is x and f.out_dim == 2 * D
    assert MLPEncoder(2 * D, ()).out_dim == 2 * D


def test_keep_dims_out_of_range_is_refused():
    with pytest.raises(ValueError, match=r"keep_dims must be in 0\.\.4"):
        StateFeatures(D, keep_dims=5)
    with pytest.raises(ValueError, match=r"network\.value_state_dims"):
        NetworkConfig(value_state_dims=-1).validate()
    with pytest.raises(UserError, match=r"^network\.value_state_dims 5: the observations are states of 4 entries"):
        MSCPAgent((D,), small_net(value_state_dims=5), AgentConfig(slow_horizon=3))
    with pytest.raises(UserError, match=r"^network\.value_state_dims 2: the observations are frames"):
        MSCPAgent((8, 8, 3), small_net(value_state_dims=2, pixel_encoder="impala_small", encoder_proj_dim=8),
                  AgentConfig(slow_horizon=3))


def test_value_on_positions_ignores_velocities_and_the_policy_does_not():
    cfg = config_from_dict({"agent": {"slow_horizon": 3}, "online": {"method": "mscp", "policy_encoder": "own"}})
    base = MSCPAgent((D,), small_net(value_state_dims=2), cfg.agent, seed=0)
    agent = online_module.OnlineMSCP(base, online_module.ActionSpec("continuous", 2), method_spec("mscp"),
                                     cfg.online, seed=1)
    rng = np.random.default_rng(0)
    s, g = rng.normal(size=(6, D)).astype(np.float32), rng.normal(size=(6, D)).astype(np.float32)
    s2, g2 = s.copy(), g.copy()
    s2[:, 2:] += 3.0
    g2[:, 2:] -= 3.0
    torch.testing.assert_close(base.value(s, g), base.value(s2, g2))
    torch.testing.assert_close(base.goal_rep(g, s), base.goal_rep(g2, s2))
    s3 = s.copy()
    s3[:, :2] += 1.0
    assert not torch.allclose(base.value(s, g), base.value(s3, g))  # positions still count
    assert agent.policy_encoder is not None and agent.policy_encoder.out_dim == D  # the policy's sees it all
    assert not np.allclose(agent.act(s, g), agent.act(s2, g))


@pytest.mark.parametrize("start", [0.0, -100.0])
def test_value_init_sets_where_v_starts(start):
    agent = MSCPAgent((D,), small_net(), AgentConfig(slow_horizon=3, value_init=start), seed=0)
    rng = np.random.default_rng(1)
    s, g = rng.normal(size=(64, D)).astype(np.float32), rng.normal(size=(64, D)).astype(np.float32)
    v = agent.value(s, g).numpy()
    assert abs(v.mean() - start) < 2.0  # the output layer's weights are small next to the bias
    vt = agent.target_value_net(agent.obs_input(torch.as_tensor(s)), agent.pair_input(
        torch.as_tensor(g), torch.as_tensor(s))).mean(0).numpy()
    np.testing.assert_allclose(vt, v, rtol=1e-5, atol=1e-5)  # the Polyak target starts where V does
