"""Example environments served by ``octorm_env`` (``catch``: octorm's toy game)."""
