"""The error every integrity and format check raises."""


class IntegrityError(RuntimeError):
    """A file on disk is not what was written: truncated, overwritten, missing, of a newer
    format, or otherwise not readable as what it claims to be."""
