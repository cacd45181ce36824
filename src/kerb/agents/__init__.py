"""Driving agents: experts, and (in later modules) the learning algorithms."""
