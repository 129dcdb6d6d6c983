"""Generic finite parameters for the step tests (imported by test modules; pytest puts tests/ on sys.path)."""
import jax
import jax.numpy as jnp
import numpy as np


def fill_params(shapes, key):
    """Values for a tree of ShapeDtypeStructs from one random draw: LayerNorm scales 1, kernels (rank >= 2)
    normal with std 1 / sqrt(fan_in), other leaves normal * 0.3. Compiling the real initialisers of the whole
    model costs about a minute on 2 loaded cores, and tests of a step need only finite parameters (the
    initialisers have tests of their own)."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(shapes)
    flat = np.asarray(jax.random.normal(key, (sum(int(np.prod(s.shape)) for _, s in leaves),)))
    out, off = [], 0
    for path, s in leaves:
        n = int(np.prod(s.shape))
        x = flat[off:off + n].reshape(s.shape)
        off += n
        if getattr(path[-1], "key", "") == "scale":
            x = np.ones(s.shape)
        elif len(s.shape) >= 2:
            x = x / np.sqrt(s.shape[0])
        else:
            x = 0.3 * x
        out.append(jnp.asarray(x, s.dtype))
    return jax.tree_util.tree_unflatten(treedef, out)
