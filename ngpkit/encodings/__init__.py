"""Input encodings: frequency (NeRF), multiresolution hash / dense grids (Instant-NGP), spherical harmonics."""

from ngpkit.encodings.frequency import FrequencyEncoding
from ngpkit.encodings.hashgrid import DenseGridEncoding, HashGridEncoding
from ngpkit.encodings.sh import SHEncoding, sh_encode

__all__ = ["DenseGridEncoding", "FrequencyEncoding", "HashGridEncoding", "SHEncoding", "sh_encode"]
