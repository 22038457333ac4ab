"""The test suite, a package so that every test and benchmark imports its helpers one way:
`from tests.support.NAME import ...` (pytest puts the repository root on sys.path for it)."""
