"""The ``ghost`` command line: thin verbs, arguments -> options -> one library call.

May import: every other ``tools`` package and below; nothing imports it.
"""
