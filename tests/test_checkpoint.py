import json

import jax
import numpy as np
import pytest

from conftest import TINY_NET, tiny_config
from qmix_rl.checkpoint import CheckpointError, load_policy_checkpoint, params_to_tensors, save_policy
from smax_runtime.fileio import load_safetensors, save_safetensors
from qmix_rl.policy import load_policy
from qmix_rl.pretrain import POLICY_FILE, run_pretraining


@pytest.fixture(scope="module")
def saved(tmp_path_factory, tiny_trained, team_env):
    path = tmp_path_factory.mktemp("ckpt") / "policy.safetensors"
    save_policy(path, tiny_trained.params, team_env.spec, TINY_NET, tiny_config().to_dict())
    return path


def test_round_trip_is_bit_for_bit(saved, tiny_trained):
    loaded = load_policy_checkpoint(saved, scenario="2s3z", network=TINY_NET)
    a, b = params_to_tensors(tiny_trained.params), params_to_tensors(loaded.params)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes()
    assert loaded.config == json.loads(json.dumps(tiny_config().to_dict()))


def test_wrong_scenario_is_refused(saved):
    with pytest.raises(CheckpointError, match="trained on scenario '2s3z', not '3s5z'"):
        load_policy_checkpoint(saved, scenario="3s5z")


def test_wrong_network_sizes_are_refused(saved):
    with pytest.raises(CheckpointError, match="network sizes"):
        load_policy_checkpoint(saved, network=TINY_NET.__class__(hidden_size=64))


@pytest.mark.parametrize("change", ["mis-shaped", "missing", "float64"])
def test_tensors_that_do_not_fit_the_metadata_are_refused(saved, tmp_path, change):
    # A file with an intact checksum whose tensors differ from the network its metadata
    # describes, checked against shapes traced from that description.
    tensors, meta = load_safetensors(saved, "policy checkpoint")
    name = sorted(tensors)[0]
    if change == "mis-shaped":
        tensors[name] = np.zeros((*tensors[name].shape, 2), tensors[name].dtype)
    elif change == "missing":
        del tensors[name]
    else:
        tensors[name] = tensors[name].astype(np.float64)
    path = tmp_path / "policy.safetensors"
    save_safetensors(path, tensors, meta)
    with pytest.raises(CheckpointError, match="does not hold the parameters its metadata"):
        load_policy_checkpoint(path, scenario="2s3z")


@pytest.mark.parametrize("damage", ["truncate", "garbage", "flip_header"])
def test_damaged_file_is_a_clear_error(saved, tmp_path, damage):
    raw = saved.read_bytes()
    bad = tmp_path / "bad.safetensors"
    if damage == "truncate":
        bad.write_bytes(raw[: len(raw) // 2])
    elif damage == "garbage":
        bad.write_bytes(b"\x80\x04 not a checkpoint")
    else:
        bad.write_bytes(raw[:8] + b"{" * 16 + raw[24:])
    with pytest.raises(CheckpointError, match="not a readable policy checkpoint"):
        load_policy_checkpoint(bad)


def _flip(path, at, out):
    raw = bytearray(path.read_bytes())
    raw[at] ^= 0x01
    out.write_bytes(bytes(raw))
    return out


def test_a_flipped_bit_in_the_weights_or_metadata_is_refused(tmp_path):
    """A bundled policy with one bit changed anywhere fails its checksum instead of loading."""
    from qmix_rl.checkpoint import resolve_policy_path

    good = resolve_policy_path("builtin:2s3z")
    raw = good.read_bytes()
    header_end = 8 + int.from_bytes(raw[:8], "little")
    in_weights = _flip(good, (header_end + len(raw)) // 2, tmp_path / "w.safetensors")
    digit = raw.index(b'hidden_size\\": ', 0, header_end) + len(b'hidden_size\\": ')
    in_config = _flip(good, digit, tmp_path / "m.safetensors")  # 64 -> 74: still valid JSON
    for bad in (in_weights, in_config):
        with pytest.raises(CheckpointError, match="do not match the checksum"):
            load_policy_checkpoint(bad)
    assert load_policy_checkpoint(good).spec.scenario == "2s3z"


def test_a_file_without_a_checksum_is_refused(saved, tmp_path):
    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    with safe_open(str(saved), framework="numpy") as f:
        meta = {k: v for k, v in f.metadata().items() if k != "sha256"}
    save_file(load_file(saved), tmp_path / "plain.safetensors", metadata=meta)
    with pytest.raises(CheckpointError, match="carries no checksum"):
        load_policy_checkpoint(tmp_path / "plain.safetensors")


def test_missing_file_and_unknown_builtin_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_policy_checkpoint(tmp_path / "nope.safetensors")
    with pytest.raises(CheckpointError, match="no bundled policy 'builtin:9z'"):
        load_policy_checkpoint("builtin:9z")


def test_public_policy_acts_in_a_raw_smax_loop(saved):
    policy = load_policy(saved)
    env = policy.make_env()
    key = jax.random.PRNGKey(0)
    obs, state = env.reset(key)
    hidden = policy.initial_hidden()
    for t in range(3):
        avail = env.get_avail_actions(state)
        actions, hidden = policy.act(hidden, obs, avail)
        assert set(actions) == set(env.agents)
        for agent, a in actions.items():
            assert bool(avail[agent][int(a)])
        obs, state, _, _, _ = env.step(jax.random.fold_in(key, t), state, actions)


def test_same_seed_same_config_same_checkpoint(tiny_run, tmp_path):
    run_pretraining(tiny_config(), tmp_path)
    a, b = (params_to_tensors(load_policy_checkpoint(d / POLICY_FILE).params)
            for d in (tiny_run, tmp_path))
    assert all(a[k].tobytes() == b[k].tobytes() for k in a)
    curves = [(d / "learning_curve.csv").read_text().splitlines() for d in (tiny_run, tmp_path)]
    strip = lambda rows: [",".join(row.split(",")[:4]) for row in rows]  # drop wall_time
    assert strip(curves[0]) == strip(curves[1])


def test_bundled_policy_loads_and_wins(team_env):
    """builtin:2s3z is what the README promises: it loads and beats the heuristic enemy."""
    from qmix_rl.rollout import greedy_rollout

    policy = load_policy("builtin:2s3z")
    assert policy.scenario == "2s3z" and policy.checkpoint.network.hidden_size == 64
    stats = jax.jit(lambda p, k: greedy_rollout(policy.team_env, policy.nets, p, k, 64))(
        policy.params, jax.random.PRNGKey(123)).stats
    assert float(np.mean(stats.won)) > 0.5


def test_streamed_safetensors_read_back_with_the_safetensors_package(tmp_path):
    import ml_dtypes
    from safetensors import safe_open
    from safetensors.numpy import load_file

    from smax_runtime.fileio import write_safetensors

    rng = np.random.default_rng(0)
    tensors = {
        "obs": rng.standard_normal((3, 5, 7)).astype(np.float16),
        "b/weights": rng.standard_normal((4, 9)).astype(np.float32),
        "bf": rng.standard_normal(6).astype(ml_dtypes.bfloat16),
        "flags": rng.random((2, 3)) < 0.5,
        "ids": np.arange(5, dtype=np.int32)[::2],  # not contiguous
        "empty": np.zeros((0, 4), np.float32),
        "scalar": np.uint32(7) * np.ones((), np.uint32),
    }
    path = tmp_path / "t.safetensors"
    write_safetensors(str(path), tensors, {"info": "{\"a\": 1}"})
    back = load_file(path)
    assert back.keys() == tensors.keys()
    for k, v in tensors.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape
        assert back[k].tobytes() == v.copy(order="C").tobytes()
    with safe_open(str(path), framework="numpy") as f:
        meta = f.metadata()
    assert meta.keys() == {"info", "sha256"} and meta["info"] == "{\"a\": 1}"
