"""Clients of the UniAD service: HTTP and zenoh clients (one interface), wire format, replay, BEV rendering."""
