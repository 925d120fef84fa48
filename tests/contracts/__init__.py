"""Contract tests: one base class per stage interface, subclassed for every implementation."""
