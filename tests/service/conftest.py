"""Registers the service fixtures. They live in `service_support` so that test modules can import
its helpers by a name no other test folder's conftest shadows."""
from service_support import service_factory, svc  # noqa: F401  (pytest fixtures)
