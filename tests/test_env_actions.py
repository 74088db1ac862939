"""The envs execute exactly the action given, or refuse it with one line (issue 21).

Actions are checked on the values as given, before any cast: an int64 ``2**32 + 1`` must not
wrap to 1, a float 2.7 must not be truncated to 2, a ``(2, 2)`` array must not be reshaped into
4 actions. Integer arguments of the constructors refuse bools, floats and strings.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch

from tibin.engine import PackingEngine
from tibin.env import BinPackEnv, BinPackVectorEnv
from tibin.types import ContainerSpec

B = 4
WRAPS = 2**32 + 1  # int32(2**32 + 1) == 1: executed as action 1 before the fix


def _vec(**kw):
    env = BinPackVectorEnv(num_envs=B, preset="pct", include_grid=False, **kw)
    env.reset(seed=0)
    return env


def _state(env):
    s = env.engine.state
    return [t.clone() for t in (s.stats, s.heights, s.ep_pos, env._ptr)]


def _unchanged(env, before):
    return all(torch.equal(a, b) for a, b in zip(before, _state(env)))


BAD_ACTIONS = {
    "int64 numpy wrapping to 1": np.array([0, 1, WRAPS, 3], dtype=np.int64),
    "int64 torch wrapping to 1": torch.tensor([0, 1, WRAPS, 3]),
    "int64 torch -2**32 wrapping to 0": torch.tensor([0, -(2**32), 2, 3]),
    "uint64 above int64": np.array([0, 1, 2, 2**63 + 3], dtype=np.uint64),
    "python int above int64": [0, 1, 2, 2**70],
    "float 2.7": np.array([2.7, 0, 0, 0]),
    "float 5.999": np.array([5.999, 0, 0, 0]),
    "integral float": np.array([2.0, 0, 0, 0]),
    "float torch": torch.tensor([0.0, 1.0, 2.0, 3.0]),
    "float in a list": [0, 1, 2.0, 3],
    "shape (2, 2)": np.zeros((2, 2), dtype=np.int64),
    "shape (2, 2) torch": torch.zeros((2, 2), dtype=torch.int64),
    "too few": [0, 1, 2],
    "scalar": 3,
    "bools": np.array([True, False, True, False]),
    "bool torch": torch.tensor([True, False, True, False]),
    "bool in a list": [0, True, 2, 3],
    "strings": ["0", "1", "2", "3"],
    "a string": "0123",
    "object array": np.array([0, 1, 2, 3], dtype=object),
    "None": None,
    "None in a list": [0, None, 2, 3],
    "nested lists": [[0, 1], [2, 3]],
    "negative": [0, 1, 2, -1],
    "too big": [0, 1, 2, 6],
}


@pytest.mark.parametrize("name", list(BAD_ACTIONS))
def test_vector_env_refuses_actions_it_would_not_execute_as_given(name):
    env = _vec()
    before = _state(env)
    with pytest.raises(ValueError, match="^actions must") as err:
        env.step(BAD_ACTIONS[name])
    assert "\n" not in str(err.value)
    assert _unchanged(env, before), "a refused step changed the bins"


def test_the_refusal_names_the_bad_value_and_bin():
    env = _vec()
    with pytest.raises(ValueError, match=r"actions must be integers in 0\.\.5, got 4294967297 at index 2"):
        env.step(np.array([0, 1, WRAPS, 3]))
    with pytest.raises(ValueError, match=r"actions must have shape \(4,\), got shape \(2, 2\)"):
        env.step(np.zeros((2, 2), dtype=np.int64))
    with pytest.raises(ValueError, match="dtype float64"):
        env.step(np.array([2.7, 0, 0, 0]))


def test_grid_mode_refuses_wrapping_actions_too():
    env = _vec(action_mode="grid", grid_actions=8)
    before = _state(env)
    for bad in (
        torch.tensor([0, 1, WRAPS, 3]),
        np.array([7.5, 0, 0, 0]),
        np.zeros((2, 2), np.int64),
        [0, 1, 2, 8],
    ):
        with pytest.raises(ValueError, match="^actions must"):
            env.step(bad)
    assert _unchanged(env, before)


VALID = {
    "int64 torch": lambda a: torch.as_tensor(a, dtype=torch.int64),
    "int32 torch": lambda a: torch.as_tensor(a, dtype=torch.int32),
    "int16 torch": lambda a: torch.as_tensor(a, dtype=torch.int16),
    "int8 torch": lambda a: torch.as_tensor(a, dtype=torch.int8),
    "uint8 torch": lambda a: torch.as_tensor(a, dtype=torch.uint8),
    "uint32 torch": lambda a: torch.as_tensor(a, dtype=torch.int64).to(torch.uint32),
    "int64 numpy": lambda a: np.asarray(a, dtype=np.int64),
    "int32 numpy": lambda a: np.asarray(a, dtype=np.int32),
    "uint64 numpy": lambda a: np.asarray(a, dtype=np.uint64),
    "python list": lambda a: [int(v) for v in a],
    "tuple of numpy ints": lambda a: tuple(np.int64(v) for v in a),
}


@pytest.mark.parametrize("name", list(VALID))
def test_valid_actions_of_every_integer_type_are_executed_as_given(name):
    """The same actions as int64 arrays and as ``name``: the same placements, step by step."""
    ref, env = _vec(), _vec()
    rng = np.random.default_rng(1)
    for _ in range(12):
        a = rng.integers(0, 6, B)
        _, r_ref, _, _, i_ref = ref.step(a)
        _, r, _, _, info = env.step(VALID[name](a))
        assert np.array_equal(info["placement"], i_ref["placement"])
        assert np.array_equal(r, r_ref)


def test_a_single_bin_vector_env_takes_shape_1_as_multidiscrete_contains():
    env = BinPackVectorEnv(num_envs=1, preset="pct", include_grid=False)
    env.reset(seed=0)
    for ok in ([2], np.array([2]), torch.tensor([2])):
        assert env.action_space.contains(np.asarray(ok))
        env.step(ok)
    for bad in (2, np.int64(2), np.array(2), torch.tensor(2), [[2]]):
        assert not env.action_space.contains(np.asarray(bad))
        with pytest.raises(ValueError, match="must have shape"):
            env.step(bad)


def test_the_hot_path_on_the_env_device_works():
    """Training passes an int64 tensor of shape (B,) on the env's device every step."""
    env = BinPackVectorEnv(num_envs=B, preset="pct", torch_obs=True, include_grid=False)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step(obs["action_mask"].argmax(dim=1))


# ---------------------------------------------------------------------------------- single env
def _single():
    env = BinPackEnv(preset="pct", include_grid=False)
    env.reset(seed=0)
    return env


SINGLE_BAD = [2.5, 2.0, np.float64(2.0), True, np.True_, "2", None, [2], np.array([2]), 6, -1, WRAPS]
SINGLE_BAD += [np.int64(WRAPS), torch.tensor(2.0), torch.tensor([2]), torch.tensor(True)]


@pytest.mark.parametrize("bad", SINGLE_BAD, ids=repr)
def test_single_env_refuses_what_is_not_one_integer_action(bad):
    env = _single()
    before = _state(env._vec)
    with pytest.raises(ValueError, match="^action must") as err:
        env.step(bad)
    assert "\n" not in str(err.value)
    assert _unchanged(env._vec, before)
    if not isinstance(bad, (bool, torch.Tensor)):  # Discrete.contains(True) is True; we refuse bools
        assert not env.action_space.contains(bad)


def test_single_env_takes_ints_numpy_scalars_and_0d_tensors():
    ref, env = _single(), _single()
    for a, given in zip(
        [2, 3, 1, 4, 0, 5], [2, np.int64(3), np.array(1), torch.tensor(4), np.uint8(0), np.int32(5)]
    ):
        _, r_ref, t_ref, _, i_ref = ref.step(a)
        _, r, t, _, info = env.step(given)
        assert (r, t) == (r_ref, t_ref) and np.array_equal(info["placement"], i_ref["placement"])


def test_single_env_through_gym_make_and_the_checker_still_takes_sampled_actions():
    env = gym.make("tibin/BinPack-v0", preset="pct")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    with pytest.raises(ValueError, match="action must"):
        env.step(2.5)


# ---------------------------------------------------------------------------------- engine
def test_engine_place_checks_before_the_int32_cast():
    eng = PackingEngine(ContainerSpec((6, 6, 6)), 2)
    eng.show(torch.tensor([[2, 2, 2]] * 2))
    before = eng.state.stats.clone()
    for bad in (torch.tensor([0, WRAPS]), np.array([0.0, 1.0]), torch.tensor([True, False]), [0, 1, 2]):
        with pytest.raises(ValueError, match="actions must"):
            eng.place(bad)
    with pytest.raises(ValueError, match="target must"):
        eng.place_at(torch.tensor([[0, 0, 0], [2**32, 0, 0]]))  # int64: would wrap to x = 0
    with pytest.raises(ValueError, match="target must"):
        eng.place_at(np.array([[0.0, 0, 0], [2.0, 0, 0]]))
    assert torch.equal(eng.state.stats, before)
    # an unmasked bin's action is not looked at (any integer), a masked one must be in range
    eng.place(torch.tensor([4, -(2**40)]), mask=torch.tensor([True, False]))
    with pytest.raises(ValueError, match="got 6 at index 1"):
        eng.place(torch.tensor([0, 6]), mask=torch.tensor([False, True]))


# ---------------------------------------------------------------------------------- arguments
BAD_INTS = [True, False, np.True_, 2.0, 2.5, "2", None, [2]]


@pytest.mark.parametrize("value", BAD_INTS, ids=repr)
@pytest.mark.parametrize("arg", ["num_envs", "max_eps", "grid_actions", "seed"])
def test_int_arguments_of_the_env_refuse_bools_floats_and_strings(arg, value):
    if arg == "seed" and value is None:
        return  # seed=None is the default
    kw = {arg: value}
    if arg == "grid_actions":
        kw["action_mode"] = "grid"
    with pytest.raises(ValueError, match=f"^{arg} must be an integer") as err:
        BinPackVectorEnv(preset="pct", **kw)
    assert "\n" not in str(err.value)
    if arg != "num_envs":
        with pytest.raises(ValueError, match=f"^{arg} must be an integer"):
            BinPackEnv(preset="pct", **kw)


@pytest.mark.parametrize("kw", [dict(num_envs=0), dict(num_envs=-3), dict(max_eps=3)], ids=str)
def test_int_arguments_of_the_env_refuse_out_of_range_values(kw):
    with pytest.raises(ValueError, match="must be an integer >="):
        BinPackVectorEnv(preset="pct", **kw)


def test_int_arguments_of_the_engine_and_reset():
    spec = ContainerSpec((6, 6, 6))
    for kw in (dict(num_bins=True), dict(num_bins=2.0), dict(num_bins="2"), dict(num_bins=0)):
        with pytest.raises(ValueError, match="^num_bins must be an integer"):
            PackingEngine(spec, **kw)
    for bad in (True, 8.0, "8"):
        with pytest.raises(ValueError, match="^grid_actions must be an integer"):
            PackingEngine(spec, 2, grid_actions=bad)
        with pytest.raises(ValueError, match="^grid_actions must be an integer"):
            PackingEngine(spec, 2).enable_grid(bad)
    env = BinPackVectorEnv(num_envs=np.int64(2), preset="pct", grid_actions=np.int32(16), action_mode="grid")
    assert env.num_envs == 2 and env.num_actions == 16 and type(env.num_envs) is int
    for bad in (True, 1.5, "3"):
        with pytest.raises(ValueError, match="^seed must be an integer"):
            env.reset(seed=bad)
        with pytest.raises(ValueError, match="^seed must be an integer"):
            _single().reset(seed=bad)
    for bad in (True, -1, 2.0):
        with pytest.raises(ValueError, match="episode"):
            env.reset(options={"episode": bad})
    env.reset(seed=np.int64(3), options={"episode": np.int64(2)})
    assert env._next_episode == 4


def test_container_spec_refuses_strings_and_bools():
    for dims in (("10", 10, 10), (10, np.True_, 10)):
        with pytest.raises(ValueError, match="positive integers"):
            ContainerSpec(dims)
    with pytest.raises(ValueError, match="max_eps must be an integer"):
        ContainerSpec((10, 10, 10), max_eps="300")
    assert ContainerSpec((10.0, 10, 10), max_eps=64.0).container_dims == (10, 10, 10)  # as before
