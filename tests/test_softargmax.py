"""Feature-grid coordinates and the spatial soft-argmax (mixri_jax/model/grid.py)."""
import jax
import jax.numpy as jnp
import numpy as np

from mixri_jax.model import STRIDE
from mixri_jax.model.grid import (bilinear_sample, cell_centres, cells_to_pixels, normalise_pixels,
                                  pixels_to_cells, soft_argmax)


def test_cell_centres_follow_the_opencv_pixel_convention():
  # Cell j covers pixels 8j .. 8j+7, whose centres (OpenCV: at integer coordinates) average to 8j + 3.5.
  cells = jnp.array([[0.0, 0.0], [1.0, 2.0], [27.0, 27.0]])
  np.testing.assert_array_equal(cells_to_pixels(cells, STRIDE), [[3.5, 3.5], [11.5, 19.5], [219.5, 219.5]])
  np.testing.assert_allclose(pixels_to_cells(cells_to_pixels(cells, STRIDE), STRIDE), cells)
  # Every pixel of cell 1 lies within half a cell of its centre; the pixels of cell 0 and 2 do not.
  own = pixels_to_cells(jnp.stack([jnp.arange(8.0, 16.0)] * 2, -1), STRIDE)
  assert np.all(np.abs(np.asarray(own) - 1.0) < 0.5)
  assert pixels_to_cells(jnp.array([7.0, 7.0]), STRIDE)[0] < 0.5
  assert pixels_to_cells(jnp.array([16.0, 16.0]), STRIDE)[0] > 1.5


def test_bilinear_sampling_at_pixels_is_exact_for_a_linear_map():
  # A feature map holding each cell centre's pixel coordinate: sampling at any interior pixel u must return
  # u itself. A half-pixel (or half-cell) shift in either convention breaks this.
  size = 8
  centre_pixels = cells_to_pixels(cell_centres(size, size), STRIDE)          # [H, W, 2] (x, y)
  uv = jnp.array([[3.5, 3.5], [10.0, 4.0], [20.25, 31.75], [59.5, 3.5], [40.0, 47.9]])
  sampled = bilinear_sample(centre_pixels, pixels_to_cells(uv, STRIDE))
  np.testing.assert_allclose(sampled, uv, atol=1e-5)
  # Outside the map the border value is repeated (finite, and masked by O = 1 downstream).
  outside = bilinear_sample(centre_pixels, pixels_to_cells(jnp.array([[-1.0, -1.0], [500.0, 2.0]]), STRIDE))
  np.testing.assert_allclose(outside, [[3.5, 3.5], [59.5, 3.5]], atol=1e-5)


def _gaussian_logits(height, width, centre, sigma, temperature):
  """Logits whose softmax at `temperature` is an isotropic Gaussian around `centre` (x, y) cells."""
  cells = np.asarray(cell_centres(height, width))
  squared = np.sum((cells - np.asarray(centre)) ** 2, axis=-1)
  return jnp.asarray(-squared / (2 * sigma ** 2) / temperature, jnp.float32)


def test_soft_argmax_finds_a_known_sub_cell_peak():
  temperature, radius = 20.0, 5.0
  for centre in [(10.3, 7.6), (3.0, 20.45), (14.5, 14.5)]:
    logits = _gaussian_logits(28, 28, centre, 1.0, temperature)
    estimate = soft_argmax(logits, temperature, radius)
    np.testing.assert_allclose(estimate, centre, atol=0.05)


def test_soft_argmax_ignores_mass_beyond_the_radius():
  temperature, radius = 20.0, 5.0
  centre = (8.2, 9.7)
  logits = _gaussian_logits(28, 28, centre, 1.0, temperature)
  # A slightly weaker plateau over every cell 7 or more cells to the right of the peak: it holds almost
  # all of the probability mass, none of it within the radius.
  far = np.asarray(cell_centres(28, 28))[..., 0] >= centre[0] + 7
  both = jnp.where(far, jnp.max(logits) - 0.01, logits)
  alone = soft_argmax(logits, temperature, radius)
  np.testing.assert_allclose(soft_argmax(both, temperature, radius), alone, atol=1e-4)
  np.testing.assert_allclose(alone, centre, atol=0.05)
  assert float(jnp.sum(jax.nn.softmax(both.reshape(-1) * temperature)[far.reshape(-1)])) > 0.9
  # The same plateau starting within the radius does pull the estimate: the radius is what protects it.
  near = np.asarray(cell_centres(28, 28))[..., 0] >= centre[0] + 3
  pulled = soft_argmax(jnp.where(near, jnp.max(logits) - 0.01, logits), temperature, radius)
  assert float(pulled[0]) - centre[0] > 0.5

def test_soft_argmax_batches_and_returns_cells():
  logits = jnp.zeros((2, 3, 8, 8)).at[1, 2, 5, 6].set(10.0)
  estimate = soft_argmax(logits, 20.0, 5.0)
  assert estimate.shape == (2, 3, 2)
  np.testing.assert_allclose(estimate[1, 2], [6.0, 5.0], atol=1e-3)


def test_normalised_pixels_span_the_image_extent():
  np.testing.assert_allclose(normalise_pixels(jnp.array([-0.5, 223.5, 111.5]), 224), [-1.0, 1.0, 0.0])
  # The Huber delta of the loss, 0.0357, is 4 px at 224.
  step = normalise_pixels(jnp.array(4.0), 224) - normalise_pixels(jnp.array(0.0), 224)
  np.testing.assert_allclose(step, 0.0357, atol=1e-4)
