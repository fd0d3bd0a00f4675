"""The embedding memory: LanceDB tables of precomputed demo embeddings (``store.memory.MemoryStore``)."""

from store.memory import MemoryStore
from store.search import Retrieved
from store.types import EncodedDemo, FrameArrays, demo_id_from_hash

__all__ = ["EncodedDemo", "FrameArrays", "MemoryStore", "Retrieved", "demo_id_from_hash"]
