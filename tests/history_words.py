"""The wording that tells a history instead of what is true now, for the README, the docs site
(tests/test_docs.py) and the code's comments and docstrings (tests/test_history.py); CHANGELOG.md is
the place for history."""

HISTORY_PATTERNS = (r"\bsession\b", r"\bissue\s*#?\d+", r"\bwas\b", r"\bwere\b", r"\bno longer\b", r"\bused to\b",
                    r"\bpreviously\b", r"tried and not kept")
