import jax
import jax.numpy as jnp
import numpy as np

from qmix_rl.replay import Segment, add, init_buffer, sample


def segments(values):
    n = len(values)
    v = jnp.asarray(values, jnp.float32)
    return Segment(
        obs=jnp.zeros((n, 3, 2, 4)), state=jnp.zeros((n, 3, 5)), avail=jnp.ones((n, 3, 2, 6), bool),
        actions=jnp.zeros((n, 3, 2), jnp.int32), reward=v[:, None].repeat(3, 1),
        done=jnp.zeros((n, 3), bool), first=jnp.zeros((n, 3), bool), valid=jnp.ones((n, 3), bool),
        hidden=jnp.zeros((n, 2, 7)),
    )


def test_buffer_overwrites_oldest_and_samples_only_filled():
    buf = init_buffer(jax.tree.map(lambda x: x[0], segments([0.0])), capacity=4)
    buf = add(buf, segments([1.0, 2.0, 3.0]))
    assert int(buf.size) == 3
    drawn = sample(buf, jax.random.PRNGKey(0), (200,)).reward[:, 0]
    assert set(np.asarray(drawn).tolist()) == {1.0, 2.0, 3.0}
    buf = add(buf, segments([4.0, 5.0]))
    assert int(buf.size) == 4
    stored = sorted(np.asarray(buf.data.reward[:, 0]).tolist())
    assert stored == [2.0, 3.0, 4.0, 5.0]  # 1.0 was the oldest
