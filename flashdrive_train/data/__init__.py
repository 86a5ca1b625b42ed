"""Driving clips: sources (synthetic world, PhysicalAI-AV), prepare, samplers, DataModules."""
