"""The wire contract without Zenoh: the key space (keys), the binary streams (codec) and the JSON message models of tracking (messages)."""
