"""Zenoh plumbing: sessions and their typed configuration (net, config), and a lossy relay for tests of a bad network."""
