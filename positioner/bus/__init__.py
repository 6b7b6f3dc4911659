"""The bus: the Bus protocol and its in-memory backend, the Zenoh session and router, security, liveliness, the loop link."""
