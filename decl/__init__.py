"""auvswarm.decl: how a parameter is declared and checked, below every other package.

- ``fields``  ``declare`` (a dataclass field with its doc, unit and limits), ``FieldError``
  and the one validator of those declarations: ``build`` (a mapping, as TOML gives it, into
  a dataclass) and ``check`` (a dataclass built in Python against its declarations).
"""
