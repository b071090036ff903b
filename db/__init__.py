"""The exemplar map: a FAISS index plus SQLite metadata."""
