"""ESPADA pipeline stages: pure, typed functions over paths (one subpackage per stage)."""
