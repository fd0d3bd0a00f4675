"""The embedding memory: LanceDB tables of precomputed demo embeddings (see ``store.memory``)."""

from store.memory import EncodedDemo, FrameArrays, MemoryStore, demo_id_from_hash
from store.search import Retrieved

__all__ = ["EncodedDemo", "FrameArrays", "MemoryStore", "Retrieved", "demo_id_from_hash"]
