"""Global image retrieval: VLAD / NetVLAD over local descriptors, learned checkpoints, retrieval recall.

from semloc.retrieval import RetrievalConfig, retrieve
pairs = retrieve(features_h5, ref_names, query_names, RetrievalConfig(num_loc=10), out_dir)
"""

from semloc.retrieval.config import RetrievalConfig
from semloc.retrieval.recall import recall_by_condition, retrieval_recall
from semloc.retrieval.retrieve import RetrievalError, read_global_descriptors, retrieve

__all__ = [
    "RetrievalConfig",
    "RetrievalError",
    "read_global_descriptors",
    "recall_by_condition",
    "retrieval_recall",
    "retrieve",
]
