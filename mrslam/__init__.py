"""mrslam: decentralized multi-robot visual SLAM with a distributed inverted index.

Implements Cieslewski & Scaramuzza, "Efficient Decentralized Visual Place
Recognition Using a Distributed Inverted Index" (RA-L 2017) as the front end of a
GTSAM pose-graph back end. See README.md and docs/ARCHITECTURE.md.
"""

__version__ = "0.1.0"

from mrslam.errors import MrslamError  # noqa: E402

__all__ = ["MrslamError", "__version__"]
