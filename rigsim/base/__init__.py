"""What every tier uses: errors, named records, the kernel compiler."""
