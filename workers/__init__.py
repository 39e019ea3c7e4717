"""Ingest workers: sources, leases and the per-camera processing loop (DESIGN.md "Service")."""
