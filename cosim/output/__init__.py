"""What runs leave behind: atomic files, images, figures, terminal tables and progress bars."""
