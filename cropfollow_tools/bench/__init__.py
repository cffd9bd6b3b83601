"""`cropfollow bench …`: one module per stage, each returning its figures as a dataclass
whose ``lines()`` the command prints."""
