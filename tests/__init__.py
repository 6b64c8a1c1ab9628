"""netfusion's tests, one folder per package."""
