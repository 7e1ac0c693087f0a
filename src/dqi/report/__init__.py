"""What a person reads: the figures (`plots`, matplotlib) and the self-contained HTML report (`html`)."""
