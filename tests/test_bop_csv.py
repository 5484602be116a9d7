"""BOP19 result csv: round trip, units, file names, and refusals that keep the file valid for bop_toolkit."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mixri_jax.bop import csv_io


def _estimates(n=5, seed=0):
  rng = np.random.default_rng(seed)
  rows = []
  for i in range(n):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed + i).as_matrix()
    T[:3, 3] = rng.uniform([-0.2, -0.2, 0.4], [0.2, 0.2, 1.5])
    rows.append((2, 3 + i // 2, 1 + i, float(rng.uniform()), T, 0.25 + i // 2))
  return csv_io.make_estimates(rows)


def test_round_trip(tmp_path):
  path = str(tmp_path / csv_io.results_filename('mixri', 'lmo', 'test'))
  estimates = _estimates()
  csv_io.write_results(path, estimates)
  again = csv_io.read_results(path)
  for name in ('scene_id', 'im_id', 'obj_id', 'score', 'time'):
    np.testing.assert_array_equal(getattr(again, name), getattr(estimates, name))
  np.testing.assert_allclose(again.T_m2c, estimates.T_m2c, rtol=1e-15, atol=1e-16)
  lines = open(path).read().splitlines()
  assert lines[0] == 'scene_id,im_id,obj_id,score,R,t,time'
  fields = lines[1].split(',')
  assert len(fields) == 7 and len(fields[4].split()) == 9
  # t is written in mm, R row-major.
  np.testing.assert_allclose(np.array(fields[5].split(), float), estimates.T_m2c[0, :3, 3] * 1000, rtol=1e-15)
  np.testing.assert_allclose(np.array(fields[4].split(), float), estimates.T_m2c[0, :3, :3].reshape(9))


def test_reads_the_bop_toolkit_line_format(tmp_path):
  path = tmp_path / 'x_lmo-test.csv'
  path.write_text('2,96,6,0.99,1 0 0 0 1 0 0 0 1,340.5 89.25 1295.0,37.4\n')  # no header, as allowed
  estimates = csv_io.read_results(str(path))
  np.testing.assert_allclose(estimates.T_m2c[0, :3, 3], [0.3405, 0.08925, 1.295])
  assert estimates.obj_id.tolist() == [6] and estimates.time.tolist() == [37.4]


def test_refuses_what_bop_toolkit_would_reject(tmp_path):
  estimates = _estimates()
  with pytest.raises(ValueError, match='different times'):
    csv_io.write_results(str(tmp_path / 'a_lmo-test.csv'), estimates._replace(time=np.arange(5.0)))
  bad = estimates.T_m2c.copy()
  bad[1, 0, 3] = np.nan
  with pytest.raises(ValueError, match='non-finite'):
    csv_io.write_results(str(tmp_path / 'a_lmo-test.csv'), estimates._replace(T_m2c=bad))
  with pytest.raises(ValueError, match='contain no "_"'):
    csv_io.results_filename('mix_ri', 'lmo')
  path = tmp_path / 'b_lmo-test.csv'
  path.write_text('scene_id,im_id,obj_id,score,R,t,time\n2,3,1,0.5,1 0 0,0 0 1,1.0\n')
  with pytest.raises(ValueError, match=r'b_lmo-test.csv:2'):
    csv_io.read_results(str(path))


def test_file_names_parse_like_bop_toolkit():
  assert csv_io.parse_results_filename('/a/mixri_lmo-test.csv') == ('mixri', 'lmo', 'test')
  assert csv_io.parse_results_filename('cnos-x_tless-test-primesense_123.csv') == ('cnos-x', 'tless',
                                                                                    'test_primesense')
  with pytest.raises(ValueError):
    csv_io.parse_results_filename('results.csv')
