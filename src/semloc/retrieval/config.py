"""Configuration of the global-retrieval step."""

from __future__ import annotations

from dataclasses import dataclass

from semloc.config import field

RETRIEVAL_METHODS = ("vlad", "netvlad", "checkpoint")
INDEX_KINDS = ("auto", "exact", "ivf", "hnsw")
KMEANS_BACKENDS = ("auto", "numpy", "faiss")


@dataclass
class RetrievalConfig:
    """How query → reference pairs are retrieved with global image descriptors.

    ``vlad``: hard-assignment VLAD of the local descriptors in the features file over a k-means
    vocabulary learned from the reference images. ``netvlad``: the NetVLAD soft assignment
    (thesis Eq. 4.4-4.6) initialised from that vocabulary. ``checkpoint``: a learned global
    descriptor loaded from ``checkpoint`` (see :mod:`semloc.retrieval.checkpoint`).
    """

    method: str = field("vlad", help="vlad | netvlad | checkpoint")
    num_loc: int = field(50, help="references retrieved per query (thesis: 50 for Aachen, 10 for 4Seasons)")
    num_clusters: int = field(64, help="vocabulary size K of VLAD / NetVLAD")
    kmeans_iterations: int = field(25, help="Lloyd iterations of the vocabulary k-means")
    max_kmeans_descriptors: int = field(100000, help="descriptors sampled from the references to learn the vocabulary")
    max_descriptors_per_image: int = field(
        0, help="aggregate at most this many best-scored keypoints per image; 0 = all"
    )
    local_norm: str = field("l2", help="local descriptor normalisation before aggregation: l2 | rootsift | none")
    intra_norm: bool = field(True, help="L2-normalise each cluster's residual sum (intra-normalisation)")
    power_norm: float = field(0.5, help="power-law exponent a: sign(v)|v|^a before the final L2 norm; 1 = off")
    pca_dim: int = field(0, help="PCA-reduce global descriptors to this size (learned on references); 0 = off")
    whiten: bool = field(True, help="whiten the PCA components (divide by sqrt of their variance)")
    netvlad_alpha: float = field(0.0, help="soft-assignment sharpness alpha; 0 = from the vocabulary (NetVLAD init)")
    checkpoint: str = field("", help="learned global descriptor: semloc checkpoint or torch.export .pt2 file")
    checkpoint_input: str = field(
        "descriptors", help="input of a .pt2 checkpoint: descriptors (1xNxD) | image (1x3xHxW)"
    )
    image_resize: int = field(640, help="longest image side fed to image-input checkpoints")
    seed: int = field(0, help="seed of the k-means sampling and initialisation (and of the IVF index training)")
    kmeans: str = field(
        "auto",
        help="vocabulary k-means: numpy (k-means++ then Lloyd, the vocabulary of semloc 0.1) | faiss (random init, "
        "faster on large samples) | auto (numpy while max_kmeans_descriptors x num_clusters <= kmeans_faiss_from)",
    )
    kmeans_faiss_from: int = field(
        50_000_000, help="kmeans=auto: use faiss once max_kmeans_descriptors x num_clusters exceeds this"
    )
    index: str = field(
        "auto",
        help="top-k search index (faiss, stored with a map): exact (inner product, the same top-k as a full "
        "sort) | ivf (inverted lists, approximate) | hnsw (graph, approximate) | auto (exact below "
        "approximate_from references, ivf from there)",
    )
    approximate_from: int = field(50_000, help="index=auto: references from which the approximate ivf index is used")
    ivf_lists: int = field(0, help="inverted lists of the ivf index; 0 = 4*sqrt(references), at most references/39")
    ivf_probe: int = field(0, help="inverted lists scanned per query (ivf); 0 = ivf_lists/8, at least 16")
    hnsw_m: int = field(32, help="graph neighbours per node of the hnsw index")
    hnsw_ef_search: int = field(128, help="search breadth of the hnsw index (higher: better recall, slower)")
    device: str = field("cpu", help="torch device for netvlad / checkpoint models")

    def __post_init__(self) -> None:
        if self.method not in RETRIEVAL_METHODS:
            raise ValueError(f"method: {self.method!r} is not one of {list(RETRIEVAL_METHODS)}")
        if self.local_norm not in ("l2", "rootsift", "none"):
            raise ValueError(f"local_norm: {self.local_norm!r} is not one of l2, rootsift, none")
        if self.checkpoint_input not in ("descriptors", "image"):
            raise ValueError(f"checkpoint_input: {self.checkpoint_input!r} is not descriptors or image")
        if self.num_loc < 1:
            raise ValueError(f"num_loc must be >= 1, got {self.num_loc}")
        if self.num_clusters < 1:
            raise ValueError(f"num_clusters must be >= 1, got {self.num_clusters}")
        if self.pca_dim < 0:
            raise ValueError(f"pca_dim must be >= 0, got {self.pca_dim}")
        if self.index not in INDEX_KINDS:
            raise ValueError(f"index: {self.index!r} is not one of {list(INDEX_KINDS)}")
        if self.kmeans not in KMEANS_BACKENDS:
            raise ValueError(f"kmeans: {self.kmeans!r} is not one of {list(KMEANS_BACKENDS)}")
        for name in ("approximate_from", "hnsw_m", "hnsw_ef_search", "kmeans_faiss_from"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("ivf_lists", "ivf_probe"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.method == "checkpoint" and not self.checkpoint:
            raise ValueError("method 'checkpoint' needs checkpoint=<path>")


@dataclass
class NetVLADTrainConfig:
    """How :func:`semloc.retrieval.train.train_netvlad` fits a NetVLAD layer (``semloc train netvlad``)."""

    num_clusters: int = field(64, help="vocabulary size K")
    iterations: int = field(300, help="optimisation steps")
    batch_size: int = field(8, help="triplets (anchors) per step")
    learning_rate: float = field(1e-3, help="Adam learning rate")
    margin: float = field(0.1, help="triplet margin on squared descriptor distances")
    positive_m: float = field(5.0, help="a positive is within this many metres ...")
    positive_deg: float = field(30.0, help="... and this many degrees of the anchor")
    negative_m: float = field(25.0, help="a negative is farther than this many metres")
    num_negatives: int = field(4, help="negatives sampled per triplet; the hardest is used")
    max_descriptors_per_image: int = field(1024, help="best-scored local descriptors used per image")
    max_kmeans_descriptors: int = field(100000, help="descriptors sampled for the initial vocabulary")
    seed: int = field(0, help="seed of the vocabulary, the triplet sampling and torch")
