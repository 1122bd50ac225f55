"""World-fixed textures of the synthetic forest: scikit-image photographs and spectral noise, as
tileable mip pyramids sampled with a per-pixel level of detail (no shimmering at a distance).

A `Texture` covers `tile_u x tile_v` metres of surface; `sample(u, v, footprint)` takes surface
coordinates in metres and the size of one pixel on the surface (metres) and returns values
trilinearly filtered from the pyramid, so fine detail is as sharp as the pixel allows and never
aliased into noise that changes from frame to frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SIZE = 512  # texels per tile side (a power of two)


def _gauss_blur_periodic(img: np.ndarray, sigma: float) -> np.ndarray:
    n = img.shape[0]
    f = np.fft.fftfreq(n)
    g = np.exp(-2.0 * (np.pi * sigma) ** 2 * (f[:, None] ** 2 + f[None, :] ** 2))
    return np.real(np.fft.ifft2(np.fft.fft2(img) * g))


def _standardize(img: np.ndarray, contrast: float = 0.2) -> np.ndarray:
    img = img - img.mean()
    img = img / (img.std() + 1e-9)
    return np.clip(0.5 + contrast * img, 0.0, 1.0)


def make_tileable(img: np.ndarray) -> np.ndarray:
    """Blend an image with its half-period shift so that it tiles without seams, keeping contrast."""
    n = img.shape[0]
    a = np.sin(np.pi * (np.arange(n) + 0.5) / n) ** 2       # 0 at the edges, 1 in the middle
    w = np.outer(a, a)
    shifted = np.roll(img, (n // 2, n // 2), axis=(0, 1))  # its seams are in the middle, where w ~ 1
    m = img.mean()
    out = (img - m) * w + (shifted - m) * (1.0 - w)
    return out / np.sqrt(w ** 2 + (1.0 - w) ** 2) + m


def photo(name: str) -> np.ndarray:
    """A greyscale texture photograph shipped in scikit-image's data folder, 512x512 float in [0, 1],
    made tileable, its slow illumination gradient removed."""
    from skimage import data
    from skimage.color import rgb2gray

    img = getattr(data, name)()
    if img.ndim == 3:
        img = rgb2gray(img[..., :3])
    img = np.asarray(img, dtype=np.float64)
    if img.max() > 1.5:
        img = img / 255.0
    h, w = img.shape
    s = min(h, w)
    img = img[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]
    if s != SIZE:
        import cv2

        img = cv2.resize(img, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
    img = make_tileable(img)
    img = img - _gauss_blur_periodic(img, SIZE / 10) + img.mean()
    return _standardize(img)


def spectral_noise(rng: np.random.Generator, beta: float = 1.0, stretch: float = 1.0,
                   f_lo: float = 1.0, f_hi: float | None = None) -> np.ndarray:
    """Tileable noise with a power-law spectrum |A(f)| ~ f^-beta between f_lo and f_hi cycles per
    tile; `stretch` > 1 elongates features along v (rows), as in bark ridges."""
    n = SIZE
    fy = np.fft.fftfreq(n) * n
    fx = np.fft.rfftfreq(n) * n
    f = np.sqrt((fx[None, :]) ** 2 + (fy[:, None] * stretch) ** 2)
    amp = np.zeros_like(f)
    hi = f_hi if f_hi is not None else n / 2
    band = (f >= f_lo) & (f <= hi)
    amp[band] = f[band] ** (-beta)
    phase = rng.uniform(0, 2 * np.pi, f.shape)
    mag = amp * rng.rayleigh(1.0, f.shape)
    img = np.fft.irfft2(mag * np.exp(1j * phase), s=(n, n))
    return _standardize(img)


@dataclass
class Texture:
    """One tileable greyscale texture with its mip pyramid, mapped onto `tile_u x tile_v` metres.

    The levels are packed into one atlas, each with a one-texel wrapped border, so that a
    bilinear lookup (cv2.remap) of any level never bleeds into its neighbours."""

    levels: list[np.ndarray]
    tile_u: float
    tile_v: float

    @staticmethod
    def from_image(img: np.ndarray, tile_u: float, tile_v: float | None = None) -> "Texture":
        img = np.asarray(img, dtype=np.float32)
        levels = [img]
        while levels[-1].shape[0] > 1:
            a = levels[-1]
            levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
        return Texture(levels, float(tile_u), float(tile_v if tile_v is not None else tile_u))

    def __post_init__(self) -> None:
        sizes = [lv.shape[0] for lv in self.levels]
        n0 = sizes[0]
        width = (n0 + 2) + (sizes[1] + 2 if len(sizes) > 1 else 0)
        height = max(n0 + 2, sum(sz + 2 for sz in sizes[1:]))
        atlas = np.zeros((height, width), np.float32)
        ox, oy = [], []
        y = 0
        for k, lv in enumerate(self.levels):
            x0, y0 = (0, 0) if k == 0 else (n0 + 2, y)
            atlas[y0:y0 + sizes[k] + 2, x0:x0 + sizes[k] + 2] = np.pad(lv, 1, mode="wrap")
            if k > 0:
                y += sizes[k] + 2
            ox.append(x0 + 1 - 0.5)  # texel centres at integer + 0.5 within a level
            oy.append(y0 + 1 - 0.5)
        self._atlas = atlas
        self._ox = np.asarray(ox, np.float32)
        self._oy = np.asarray(oy, np.float32)
        self._size = np.asarray(sizes, np.float32)
        self.texel_m = float(np.sqrt(self.tile_u * self.tile_v)) / n0

    def _remap(self, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
        import cv2

        n = len(mx)
        cols = 1024
        rows = -(-n // cols)
        pad = rows * cols - n
        if pad:
            mx = np.concatenate([mx, np.zeros(pad, np.float32)])
            my = np.concatenate([my, np.zeros(pad, np.float32)])
        out = cv2.remap(self._atlas, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1)[:n]

    def sample(self, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Texture value at surface coordinates (metres), filtered for a pixel of `footprint_m` metres."""
        if len(u_m) == 0:
            return np.zeros(0, np.float32)
        u = np.asarray(u_m, dtype=np.float32) * np.float32(1.0 / self.tile_u)
        v = np.asarray(v_m, dtype=np.float32) * np.float32(1.0 / self.tile_v)
        u -= np.floor(u)
        v -= np.floor(v)
        fp = np.asarray(footprint_m, dtype=np.float32) * np.float32(1.0 / self.texel_m)
        top = len(self.levels) - 1
        lod = np.minimum(np.log2(np.maximum(fp, np.float32(1.0))), np.float32(top))
        l0 = np.minimum(lod.astype(np.int64), top - 1)
        f = lod - l0.astype(np.float32)
        s0 = self._size[l0]
        a = self._remap(self._ox[l0] + u * s0, self._oy[l0] + v * s0)
        l1 = l0 + 1
        s1 = s0 * np.float32(0.5)
        b = self._remap(self._ox[l1] + u * s1, self._oy[l1] + v * s1)
        return a + (b - a) * f


def triplanar(tex: Texture, p: np.ndarray, n: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Sample `tex` projected along the three world axes, blended by the normal (for blobs).

    Sharp weights (|n|^8, those under 5 % dropped) keep most points to one or two lookups."""
    w = np.abs(n).astype(np.float32) ** 8
    w /= w.sum(axis=1, keepdims=True)
    w[w < 0.05] = 0.0
    out = np.zeros(len(p), np.float32)
    for axis, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):
        sel = np.nonzero(w[:, axis])[0]
        if len(sel):
            out[sel] += w[sel, axis] * tex.sample(p[sel, i], p[sel, j], footprint[sel])
    return out / w.sum(axis=1)


@dataclass
class TextureSet:
    """All textures the shader uses, built once per world (procedural ones from the world's seed)."""

    grass: Texture
    gravel: Texture
    dirt: Texture
    fine: Texture
    macro_a: Texture
    macro_b: Texture
    bark: Texture
    bark_photo: Texture
    leaves: Texture
    foliage: Texture

    @staticmethod
    def build(rng: np.random.Generator) -> "TextureSet":
        grass = photo("grass")
        gravel = photo("gravel")
        dirt = photo("moon")
        # leaf clumps: band-limited noise pushed towards two levels (leaves / dark gaps) + a photo
        clumps = spectral_noise(rng, beta=0.6, f_lo=6, f_hi=120)
        clumps = np.clip((clumps - 0.5) * 2.2 + 0.5, 0.0, 1.0)
        leaves_img = _standardize(0.65 * clumps + 0.35 * photo("grass"), 0.25)
        # big leafy clumps with dark gaps between them (crowns and bushes seen from afar)
        foliage = spectral_noise(rng, beta=0.5, f_lo=3, f_hi=50)
        foliage = np.clip((foliage - 0.5) * 2.5 + 0.5, 0.0, 1.0)
        return TextureSet(
            grass=Texture.from_image(grass, 2.9),
            gravel=Texture.from_image(gravel, 2.3),
            dirt=Texture.from_image(dirt, 5.3),
            fine=Texture.from_image(spectral_noise(rng, beta=0.7, f_lo=2), 1.1),
            macro_a=Texture.from_image(spectral_noise(rng, beta=1.6, f_lo=1, f_hi=60), 29.0),
            macro_b=Texture.from_image(spectral_noise(rng, beta=1.2, f_lo=1, f_hi=120), 7.3),
            bark=Texture.from_image(_standardize(spectral_noise(rng, beta=0.8, stretch=5.0, f_lo=2), 0.27), 1.0, 3.1),
            bark_photo=Texture.from_image(gravel, 0.8, 2.6),
            leaves=Texture.from_image(leaves_img, 2.1),
            foliage=Texture.from_image(foliage, 6.7),
        )
