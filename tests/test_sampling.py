"""Tests of texrelief.sampling's padded maps: the wrap padding against modular indexing."""
import pytest
import torch

from texrelief.sampling import PointSampler, prepare, prepare_packed


def wrapped(tex):
    """Brute force: padded texel (i, j) is texel ((i - 1) mod h, (j - 1) mod w) (GL_REPEAT)."""
    h, w = tex.shape[-2:]
    rows = [(i - 1) % h for i in range(h + 2)]
    cols = [(j - 1) % w for j in range(w + 2)]
    return tex[:, :, rows][:, :, :, cols]


@pytest.mark.parametrize("m,h,w", [(1, 1, 1), (2, 1, 4), (1, 5, 1), (3, 2, 2), (1, 5, 7), (2, 33, 17)])
@pytest.mark.parametrize("channels", [(1,), (3,), (3, 3, 1), (1, 2)])
def test_packed_padding_is_the_wrap_of_the_concatenation(m, h, w, channels):
    texs = [torch.rand(m, c, h, w, dtype=torch.float64) for c in channels]
    pm = prepare_packed(texs)
    assert (pm.h, pm.w) == (h, w)
    assert torch.equal(pm.data, wrapped(torch.cat(texs, 1)))
    if pm.channels > 1:  # a bilinear tap reads its channels from one cache line
        assert pm.data.is_contiguous(memory_format=torch.channels_last)
    else:
        assert pm.data.is_contiguous()
    assert torch.equal(prepare(texs[0]).data, wrapped(texs[0]))


def test_packed_maps_get_their_own_gradients():
    a = torch.rand(1, 3, 6, 5, dtype=torch.float64, requires_grad=True)
    b = torch.rand(1, 1, 6, 5, dtype=torch.float64, requires_grad=True)
    uv = torch.rand(40, 2, dtype=torch.float64) * 3 - 1  # wraps on every side

    def f(a, b):
        return PointSampler(prepare_packed([a, b]))(uv)

    assert torch.autograd.gradcheck(f, (a, b))
    # each map's channels go to its own slice of the packed texture
    out = f(a, b)
    out[:, 3].sum().backward()
    assert a.grad.abs().sum() == 0 and b.grad.abs().sum() > 0
