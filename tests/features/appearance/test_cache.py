"""The on-disk query-feature cache: hits, distinct keys, corrupt files, file mode."""

import os
import stat

import numpy as np

from flose.features.appearance.query import query_features
from flose.features.appearance.registry import make_backend


def test_query_cache_identical_and_not_recomputed(tmp_path, cube, cube_points, renderer):
    b = make_backend("rgb", input_size=48)
    calls = []
    dense = b.dense
    b.dense = lambda imgs: (calls.append(len(imgs)), dense(imgs))[1]
    q1 = query_features(b, cube, cube_points, n_views=8, cache_dir=tmp_path, renderer=renderer)
    n1 = len(calls)
    assert n1 > 0
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and files[0].suffix == ".safetensors"
    q2 = query_features(b, cube, cube_points, n_views=8, cache_dir=tmp_path, renderer=renderer)
    assert len(calls) == n1  # the backend did not run again
    np.testing.assert_array_equal(q1.features, q2.features)
    np.testing.assert_array_equal(q1.counts, q2.counts)
    assert q1.coverage == q2.coverage
    # other points or settings -> another entry; a corrupt file is recomputed
    query_features(b, cube, cube_points[:100], n_views=8, cache_dir=tmp_path, renderer=renderer)
    assert len(list(tmp_path.glob("*.safetensors"))) == 2 and not list(tmp_path.glob("*.tmp"))
    files[0].write_bytes(b"garbage")
    q3 = query_features(b, cube, cube_points, n_views=8, cache_dir=tmp_path, renderer=renderer)
    np.testing.assert_array_equal(q1.features, q3.features)


def test_cache_file_has_the_umask_mode(tmp_path, cube, cube_points, renderer):
    """Cache files get the mode open() would give (0o666 & ~umask), not mkstemp's 0600."""
    query_features(make_backend("rgb", input_size=32), cube, cube_points[:50], n_views=2, cache_dir=tmp_path,
                   renderer=renderer)
    (f,) = tmp_path.glob("*.safetensors")
    um = os.umask(0)
    os.umask(um)
    assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~um
