"""Secured deployments: roles and access control (access), certificates and credential files, the router's count of denials."""
