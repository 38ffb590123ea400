"""What a design leaves behind: tables and numbers, the report, the pictures, the trace, safe output files."""
