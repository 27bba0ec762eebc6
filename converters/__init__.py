"""One module per source; each registers a :class:`defm_data.convert.converter.Converter` subclass.

Installed as ``defm_data.converters`` (see pyproject.toml); import a converter by name with
``defm_data.convert.converter.get_converter(name)``.
"""
