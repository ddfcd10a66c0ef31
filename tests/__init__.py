"""Test suite of MPCu Lab's science core (a package so modules can share tests.support)."""
