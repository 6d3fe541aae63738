"""Tests of texrelief.sampling's padded maps: the wrap padding against modular indexing."""
import pytest
import torch

from texrelief.sampling import TEXEL_ALIGN, PointSampler, aligned_channels, prepare, prepare_packed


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


def test_aligned_channels_round_wide_texels_up_to_whole_32_byte_slots():
    assert [aligned_channels(c) for c in range(1, 5)] == [1, 2, 3, 4]  # narrow texels stay as they are
    for c in range(5, 3 * TEXEL_ALIGN + 1):
        a = aligned_channels(c)
        assert a % TEXEL_ALIGN == 0 and c <= a < c + TEXEL_ALIGN


@pytest.mark.parametrize("channels", [(3, 3, 1), (3, 2), (3, 3, 3)])
def test_aligned_storage_adds_zero_channels_and_fetches_the_same_values(channels):
    texs = [torch.rand(2, c, 9, 6, dtype=torch.float64) for c in channels]
    given = sum(channels)
    pm = prepare_packed(texs, aligned_channels(given))
    assert pm.channels == aligned_channels(given) > given
    assert pm.data.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(pm.data[:, :given], wrapped(torch.cat(texs, 1)))
    assert not pm.data[:, given:].any()
    uv = torch.rand(300, 2, dtype=torch.float64) * 3 - 1
    for m in range(2):  # each map of the batch: the fetch's first channels are the unaligned map's
        one = lambda p: PointSampler(type(p)(p.data[m:m + 1], p.h, p.w))(uv)  # noqa: E731
        got, ref = one(pm), one(prepare_packed(texs))
        assert torch.equal(got[:, :given], ref)
        assert not got[:, given:].any()


def test_packed_storage_cannot_drop_channels():
    with pytest.raises(ValueError, match="channels=3 is fewer than the maps' 4"):
        prepare_packed([torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4)], 3)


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
