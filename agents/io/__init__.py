"""Plumbing every agent shares: the Zenoh session, AgentIO, the steady clock, bounded queues."""
