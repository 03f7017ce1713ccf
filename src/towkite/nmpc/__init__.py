"""nmpc"""
